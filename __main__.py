"""``python -m soundgeom``: the command line."""

from soundgeom.pipeline.cli import main

raise SystemExit(main())
