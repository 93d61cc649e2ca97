"""Reproduce a paper experiment: ``python scripts/reproduce.py NAME [--quick] [--out DIR]``.

The same as ``soundgeom reproduce NAME``; ``python scripts/reproduce.py --help`` lists the
experiments (for example ``table-experiment``, ``toa-fig1``, ``toa-fig2``).
"""

from __future__ import annotations

import sys

from soundgeom.pipeline.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["reproduce", *sys.argv[1:]]))
