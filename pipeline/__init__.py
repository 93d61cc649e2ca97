"""soundgeom pipeline: recording folders in, geometry, tables and plots out.

The pipeline composes :mod:`detectors` and :mod:`solvers` and owns all I/O and plotting.
"""

__version__ = "0.1.0"
