"""Reproductions of the papers' experiments, reachable as ``soundgeom reproduce NAME``.

Each module registers its experiments with :func:`experiment`; ``MODULES`` lists them.
Monte-Carlo experiments (``trials=True``) take a ``client`` too and spread their trials
over it with :func:`pipeline.engine.map_seeds` (``soundgeom reproduce NAME --workers N``).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

MODULES = [
    "soundgeom.pipeline.experiments.toa_paper",
    "soundgeom.pipeline.experiments.refine_table",
    "soundgeom.pipeline.experiments.audio",
    "soundgeom.pipeline.experiments.tdoa_paper",
    "soundgeom.pipeline.experiments.crlb_montecarlo",
    "soundgeom.pipeline.experiments.async_devices",
]


@dataclass(frozen=True)
class Experiment:
    name: str
    help: str
    run: Callable[..., object]  # run(out_dir: Path, *, quick: bool, seed: int) -> object
    #: run also takes ``client`` (a Dask client or None) and maps its trials over it
    trials: bool = False


REGISTRY: dict[str, Experiment] = {}


def experiment(
    name: str, help: str, *, trials: bool = False
) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Register ``run(out_dir, *, quick=False, seed=0)`` as ``soundgeom reproduce NAME``
    (with ``trials=True``: ``run(out_dir, *, quick=False, seed=0, client=None)``)."""

    def deco(fn: Callable[..., object]) -> Callable[..., object]:
        REGISTRY[name] = Experiment(name, help, fn, trials)
        return fn

    return deco


def load_all() -> dict[str, Experiment]:
    for mod in MODULES:
        importlib.import_module(mod)
    return REGISTRY


def finish(
    out_dir: Path,
    name: str,
    title: str,
    table: str,
    data: dict,
    plots: Iterable[tuple[str, Callable[[Path], None]]] = (),
) -> Path:
    """Write an experiment's figures, ``table.md`` and ``results.json`` to OUT/NAME
    (atomically) and print its table."""
    from ..atomic import staged_dir, write_text

    dest = Path(out_dir) / name
    with staged_dir(dest) as tmp:
        for fname, plot in plots:
            plot(tmp / fname)
        write_text(tmp / "table.md", f"# {title}\n\n{table}\n")
        write_text(tmp / "results.json", json.dumps(data, indent=2) + "\n")
    print(f"{title}\n\n{table}\n\nwritten to {dest}/")
    return dest
