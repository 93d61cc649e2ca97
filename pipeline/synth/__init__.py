"""Synthetic recordings with known geometry: room simulation, source signals, scenarios.

>>> from soundgeom.pipeline.synth import make_scenario            # doctest: +SKIP
>>> make_scenario("claps", "out/claps", seed=1, take=0)  # doctest: +SKIP
>>> make_scenario("table", "out/real", transducers="real")  # doctest: +SKIP
>>> from soundgeom.pipeline.synth import make_measured            # doctest: +SKIP
>>> make_measured("rirs.npz", "out/measured", signal="sweep", snr_db=30)  # doctest: +SKIP

The heavy names (which import pyroomacoustics) load on first use, so that importing
:mod:`pipeline.synth.catalog` (the CLI does) stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

from .catalog import DEFAULTS, SCENARIOS

__all__ = [
    "DEFAULTS",
    "SCENARIOS",
    "Scene",
    "Synthesis",
    "build_scene",
    "load_rirs",
    "make_measured",
    "make_scenario",
    "make_takes",
    "measured",
    "rooms",
    "signals",
    "simrirs",
    "synthesize",
    "synthesize_measured",
    "transducers",
]

_LAZY = {"Scene", "Synthesis", "build_scene", "make_scenario", "make_takes", "synthesize"}
_MEASURED = {"load_rirs", "make_measured", "synthesize_measured"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(".scenarios", __name__), name)
    if name in _MEASURED:
        return getattr(importlib.import_module(".measured", __name__), name)
    if name in ("rooms", "signals", "measured", "transducers", "simrirs"):
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
