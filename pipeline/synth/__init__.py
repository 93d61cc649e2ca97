"""Synthetic recordings with known geometry: room simulation, source signals, scenarios.

>>> from pipeline.synth import make_scenario            # doctest: +SKIP
>>> make_scenario("claps", "out/claps", seed=1, take=0)  # doctest: +SKIP
"""

from .scenarios import (
    SCENARIOS,
    Scene,
    Synthesis,
    build_scene,
    make_scenario,
    make_takes,
    synthesize,
)

__all__ = [
    "SCENARIOS",
    "Scene",
    "Synthesis",
    "build_scene",
    "make_scenario",
    "make_takes",
    "synthesize",
]
