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
PENDING: set[str] = set()  # every module is checked
#: The dimension of a minimal problem (the only argument a minimal solver may take
#: positionally after its matrix).
PROBLEM = {"dim", "p", "receiver_dim"}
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
    rest = params[first + 1 :]
    for k, p in enumerate(rest):
        is_data = p.default is p.empty and any(t in str(p.annotation) for t in DATA)
        is_model = p.name == "model"  # "toa" / "tdoa" says what the matrix is
        # a minimal solver's one dimension (``solve_lower_dim(D, 2)``) names the problem it
        # solves; it may stay positional when it is the only argument after the matrix
        is_problem = p.name in PROBLEM and k == 0 and len(rest) == 1
        if not (is_data or is_model or is_problem):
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

    def f(M: np.ndarray, dim: int = 3, sigma: float | None = None) -> None: ...

    def g(M: np.ndarray, *, dim: int = 3) -> None: ...

    def h(M: np.ndarray, dim: int = 3, *, sigma: float | None = None) -> None: ...

    def k(M: np.ndarray, sigma: float | None = None) -> None: ...

    # tdoa.calibrate(Z, 3, 2) meaning sigma = 2 m: caught; a minimal solver's one dimension
    # alone (solve_lower_dim(D, 2)) is the problem's name, not an option
    assert positional_options(f) == ["dim", "sigma"] and positional_options(g) == []
    assert positional_options(h) == [] and positional_options(k) == ["sigma"]
