"""Reproductions of the papers' experiments, reachable as ``soundgeom reproduce NAME``.

Each module registers its experiments with :func:`experiment`; ``MODULES`` lists them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

MODULES = [
    "pipeline.experiments.toa_paper",
    "pipeline.experiments.refine_table",
    "pipeline.experiments.audio",
    "pipeline.experiments.tdoa_paper",
]


@dataclass(frozen=True)
class Experiment:
    name: str
    help: str
    run: Callable[..., object]  # run(out_dir: Path, *, quick: bool, seed: int) -> object


REGISTRY: dict[str, Experiment] = {}


def experiment(name: str, help: str) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Register ``run(out_dir, *, quick=False, seed=0)`` as ``soundgeom reproduce NAME``."""

    def deco(fn: Callable[..., object]) -> Callable[..., object]:
        REGISTRY[name] = Experiment(name, help, fn)
        return fn

    return deco


def load_all() -> dict[str, Experiment]:
    for mod in MODULES:
        importlib.import_module(mod)
    return REGISTRY
