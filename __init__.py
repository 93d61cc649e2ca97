"""soundgeom: multichannel recordings in, geometry out.

Microphone and source positions, and emission times, from time-of-arrival (TOA) and
time-difference-of-arrival (TDOA) measurements, with no anchors.

Subpackages
-----------
soundgeom.detectors
    Multichannel audio arrays -> arrival times in seconds, with confidences.
soundgeom.solvers
    TOA / TDOA matrices in metres -> :class:`soundgeom.solvers.Geometry`.
soundgeom.pipeline
    Recording folders, the command line, experiments, synthetic rooms, plots and reports.
"""

#: The one version source (pyproject.toml reads it: ``dynamic = ["version"]``).
__version__ = "0.1.0"
