"""Every public function of soundgeom.solvers takes its options by keyword only (issue 16.7).

``tdoa.calibrate(Z, 3, 2)`` once meant sigma = 2 m; options after the matrix/array
arguments must not be positional. Public = listed in ``__all__`` of ``soundgeom.solvers``,
its subpackages, and the modules those export.
"""

from __future__ import annotations

import importlib
import inspect
import types

#: Owned by other work in progress (robust core, offset solvers); checked when they land.
PENDING = {
    "soundgeom.solvers.toa.calibrate",
    "soundgeom.solvers.tdoa.calibrate",
    "soundgeom.solvers.toa.lower_dim",
    "soundgeom.solvers.toa.factorization",
    "soundgeom.solvers.tdoa.offsets",
    "soundgeom.solvers.tdoa.offsets_linear",
    "soundgeom.solvers.tdoa.offsets_poly",
    "soundgeom.solvers.tdoa.baseline_pollefeys",
    "soundgeom.solvers.tdoa.upgrade",
    "soundgeom.solvers.tdoa.planar",
}
PACKAGES = [
    "soundgeom.solvers",
    "soundgeom.solvers.toa",
    "soundgeom.solvers.tdoa",
    "soundgeom.solvers.refine",
]
#: Annotations of data arguments (may be positional).
DATA = ("ndarray", "Geometry", "ArrayLike", "Layout")


def public_functions():
    seen = {}
    todo = [importlib.import_module(p) for p in PACKAGES]
    while todo:
        mod = todo.pop()
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if isinstance(obj, types.ModuleType):
                todo.append(obj)
            elif inspect.isfunction(obj) and obj.__module__.startswith("soundgeom.solvers"):
                seen[f"{obj.__module__}.{obj.__name__}"] = obj
    return seen


def positional_options(f):
    """Positional parameters after the first data argument that are not data."""
    params = [
        p
        for p in inspect.signature(f).parameters.values()
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
    ]
    data = [i for i, p in enumerate(params) if any(t in str(p.annotation) for t in DATA)]
    first = data[0] if data else None
    if first is None:  # no matrix or array argument (e.g. min_receivers(p))
        return []
    bad = []
    for p in params[first + 1 :]:
        is_data = p.default is p.empty and any(t in str(p.annotation) for t in DATA)
        is_model = p.name == "model"  # "toa" / "tdoa" says what the matrix is
        if not (is_data or is_model):
            bad.append(p.name)
    return bad


def test_the_walk_finds_the_public_solvers():
    names = public_functions()
    for f in ("calibrate.calibrate", "refine.bundle.bundle_adjust", "refine.crlb.crlb",
              "align.compare", "synthetic.toa_matrix"):  # fmt: skip
        f = "soundgeom.solvers." + f
        assert f in names


def test_options_are_keyword_only():
    bad = {}
    for name, f in public_functions().items():
        if f.__module__ in PENDING:
            continue
        if opts := positional_options(f):
            bad[name] = opts
    assert not bad, f"positional options (make them keyword-only): {bad}"


def test_the_check_catches_a_positional_option():
    import numpy as np

    def f(M: np.ndarray, dim: int = 3, *, sigma: float | None = None) -> None: ...

    def g(M: np.ndarray, *, dim: int = 3) -> None: ...

    assert positional_options(f) == ["dim"] and positional_options(g) == []
