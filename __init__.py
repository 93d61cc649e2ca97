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

Entry points (imported on first use): :func:`soundgeom.process` (a recording folder or
audio arrays -> geometry, report), :func:`soundgeom.detect`, :func:`soundgeom.solve` (a
TOA/TDOA matrix or CSV -> named geometry), :func:`soundgeom.calibrate` (the solvers-level
entry that chooses the sub-model), :class:`soundgeom.Geometry`.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Geometry", "__version__", "calibrate", "detect", "process", "solve"]

#: The one version source (pyproject.toml reads it: ``dynamic = ["version"]``).
__version__ = "0.1.0"

#: The main entry points, imported on first use so that ``import soundgeom`` stays cheap.
_LAZY = {
    "calibrate": "soundgeom.solvers.calibrate",
    "Geometry": "soundgeom.solvers.geometry",
    "process": "soundgeom.pipeline.process",
    "detect": "soundgeom.pipeline.process",
    "solve": "soundgeom.pipeline.solving",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'soundgeom' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_LAZY))
