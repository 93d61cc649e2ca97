"""soundgeom pipeline: recording folders in, geometry, tables and plots out.

The pipeline composes :mod:`detectors` and :mod:`solvers` and owns all I/O and plotting.
"""

from soundgeom import __version__

# (``process`` and ``detect`` are at the top: ``soundgeom.process``; here ``process`` is
# the module of that name)
__all__ = ["SolveResult", "__version__", "solve"]

_LAZY = {
    "solve": "soundgeom.pipeline.solving",
    "SolveResult": "soundgeom.pipeline.solving",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'soundgeom.pipeline' has no attribute {name!r}")
