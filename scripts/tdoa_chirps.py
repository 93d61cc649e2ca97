"""Reproduce ``tdoa-chirps``: ``python scripts/tdoa_chirps.py [--quick] [--out DIR] [--seed N]``.

The same as ``soundgeom reproduce tdoa-chirps`` (see :mod:`pipeline.experiments.tdoa_paper`).
"""

from __future__ import annotations

import sys

from soundgeom.pipeline.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["reproduce", "tdoa-chirps", *sys.argv[1:]]))
