"""Synthetic recordings with known geometry: room simulation, source signals, scenarios.

>>> from soundgeom.pipeline.synth import make_scenario            # doctest: +SKIP
>>> make_scenario("claps", "out/claps", seed=1, take=0)  # doctest: +SKIP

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
    "make_scenario",
    "make_takes",
    "rooms",
    "signals",
    "synthesize",
]

_LAZY = {"Scene", "Synthesis", "build_scene", "make_scenario", "make_takes", "synthesize"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(".scenarios", __name__), name)
    if name in ("rooms", "signals"):
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
