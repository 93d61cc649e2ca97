"""Reproduce ``tdoa-fig2``: ``python scripts/tdoa_fig2.py [--quick] [--out DIR] [--seed N]``.

The same as ``soundgeom reproduce tdoa-fig2`` (see :mod:`pipeline.experiments.tdoa_paper`).
"""

from __future__ import annotations

import sys

from soundgeom.pipeline.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["reproduce", "tdoa-fig2", *sys.argv[1:]]))
