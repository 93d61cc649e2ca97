"""soundgeom pipeline: recording folders in, geometry, tables and plots out.

The pipeline composes :mod:`detectors` and :mod:`solvers` and owns all I/O and plotting.
"""

from soundgeom import __version__

__all__ = ["__version__"]
