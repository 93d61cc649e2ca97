"""Matrix in, geometry out: the Python face of ``soundgeom solve``.

:func:`solve` reads a TOA or TDOA matrix (an array, or a CSV file with optional row and
column labels), solves it with :func:`soundgeom.solvers.calibrate` (the sub-model chosen by
evidence unless ``receiver_dim`` is given), names the nodes, collects the warnings the
command line prints, and optionally writes ``positions.csv`` and ``geometry.json``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soundgeom.errors import InputError
from soundgeom.solvers import Geometry
from soundgeom.solvers._input import check_matrix

from . import __version__
from .atomic import staged_dir, write_text
from .tables import geometry_json, read_matrix, write_positions

__all__ = ["LOW_INLIERS", "SolveResult", "solve", "undetermined_nodes", "undetermined_warnings"]

log = logging.getLogger("soundgeom")
#: Inlier fraction below which the fit is reported as doubtful.
LOW_INLIERS = 0.7


@dataclass
class SolveResult:
    """What :func:`solve` found.

    Attributes
    ----------
    geometry : Geometry
        3-D positions (metres) named after the matrix labels (``mic1``... / ``spk1``... or
        ``event1``... without labels); ``geometry.model`` is the chosen sub-model.
    matrix : ndarray, shape (m, n)
        The solved matrix, metres (rows = receivers).
    model : {"toa", "tdoa"}
    solver : str
        One line: the chosen sub-model, how it was chosen, the minimal problem.
    warnings : list of str
        What the command line prints as warnings.
    emission_s : ndarray, shape (n,) or None
        TDOA: each sound's emission time, seconds (offset / speed of sound).
    out : Path or None
        Where the outputs were written.
    """

    geometry: Geometry
    matrix: np.ndarray
    model: str
    solver: str
    warnings: list[str] = field(default_factory=list)
    emission_s: np.ndarray | None = None
    out: Path | None = None

    def _residual_mm(self) -> tuple[np.ndarray, np.ndarray]:
        g, M = self.geometry, self.matrix
        res = M - _model_matrix(g, self.model)
        ok = np.isfinite(res)
        inl = ok if g.inliers is None else ok & g.inliers
        return 1000 * res, inl

    def summary_dict(self) -> dict:
        """The summary as plain data (``soundgeom solve --json``)."""
        g, M = self.geometry, self.matrix
        res, inl = self._residual_mm()
        r = res[inl]
        d = {
            "solver": self.solver,
            "model": g.model,
            "receivers": g.m,
            "senders": g.n,
            "entries": int(np.isfinite(M).sum()),
            "entries total": int(M.size),
            "inliers": int(inl.sum()),
            "residual RMS (mm)": float(np.sqrt(np.mean(r**2))) if r.size else None,
            "residual max (mm)": float(np.max(np.abs(r))) if r.size else None,
            "noise (mm)": None if g.noise_m is None else 1000 * g.noise_m,
            "warnings": list(self.warnings),
        }
        if g.latency_m is not None:
            d["latency (m)"] = float(g.latency_m)
            d["latency 1-sigma (m)"] = g.latency_std_m
        if g.receiver_delays_m is not None:  # kept (forced or by the criterion)
            names = g.receiver_names or [f"mic{i + 1}" for i in range(g.m)]
            d["receiver delays (m)"] = dict(zip(names, map(float, g.receiver_delays_m),
                                                strict=True))  # fmt: skip
            d["receiver delays 1-sigma (m)"] = [float(v) for v in g.receiver_delays_std_m]
        if self.emission_s is not None:
            names = g.sender_names or [f"event{j + 1}" for j in range(g.n)]
            d["emission_s"] = dict(zip(names, self.emission_s.tolist(), strict=True))
        if self.out is not None:
            d["written"] = [str(self.out / "positions.csv"), str(self.out / "geometry.json")]
        return d

    def summary(self) -> str:
        """The lines ``soundgeom solve`` prints."""
        g, M = self.geometry, self.matrix
        res = M - _model_matrix(g, self.model)
        ok = np.isfinite(res)
        inl = ok if g.inliers is None else ok & g.inliers
        rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("nan")
        lines = [f"solver        {self.solver}", f"receivers     {g.m}"]
        if self.model == "toa":
            mx = float(np.max(np.abs(res[ok]))) if ok.any() else float("nan")
            lines += [
                f"senders       {g.n}",
                f"entries       {int(ok.sum())} of {M.size}",
                f"residual RMS  {1000 * rms:.3f} mm (max {1000 * mx:.3f} mm)",
            ]
            if g.latency_m is not None:
                sd = 1000 * (g.latency_std_m or float("nan"))
                lines.append(f"latency       {1000 * g.latency_m:.3f} mm (1-sigma {sd:.3f} mm)")
        else:
            lines += [
                f"senders       {g.n} ({int(np.isnan(g.offsets).sum())} undetermined)",
                f"inliers       {int(inl.sum())} of {int(np.isfinite(M).sum())} entries",
                f"residual RMS  {1000 * rms:.3f} mm (inliers)",
            ]
        if g.receiver_delays_m is not None:
            names = g.receiver_names or [f"mic{i + 1}" for i in range(g.m)]
            each = ", ".join(f"{n} {1000 * v:+.3f}" for n, v in zip(names, g.receiver_delays_m,
                                                                    strict=True))  # fmt: skip
            lines.append(f"receiver delays (mm)  {each}")
        if self.out is not None:
            o = self.out
            lines.append(f"written       {o / 'positions.csv'}, {o / 'geometry.json'}")
        return "\n".join(lines)


def solve(
    matrix: np.ndarray | str | Path,
    model: str = "toa",
    *,
    dim: int = 3,
    receiver_dim: int | None = None,
    sigma: float | None = None,
    transpose: bool = False,
    speed_of_sound: float = 343.0,
    out: str | Path | None = None,
    seed: int = 0,
    latency: bool = False,
    receiver_delays: bool | str = "auto",
) -> SolveResult:
    """Solve a TOA or TDOA matrix for receiver and sender positions (``soundgeom solve``).

    Parameters
    ----------
    matrix : ndarray, shape (m, n), or path
        Metres, rows = receivers, NaN (or an empty CSV cell) where missing. A path is read
        with :func:`soundgeom.pipeline.tables.read_matrix`; its row and column labels, when
        present, name the nodes.
    model : {"toa", "tdoa"}
    dim : int
        Space dimension (3; 2 for a plane).
    receiver_dim : int, optional
        The receivers' dimension when known (TOA: 1 or 2; TDOA: 2); default: chosen from
        the data by :func:`soundgeom.solvers.calibrate`.
    sigma : float, optional
        Measurement noise standard deviation, metres.
    transpose : bool
        The matrix has one row per sender.
    speed_of_sound : float
        m/s, the one the matrix was made with: TDOA emission times are offsets / c.
    out : path, optional
        Write ``positions.csv`` and ``geometry.json`` there (atomically).
    seed : int
        Randomness of the robust estimator.
    latency : bool
        TOA: estimate one delay common to every entry (metres; ``geometry.latency_m``).
    receiver_delays : bool or "auto"
        A constant delay per receiver (metres; ``geometry.receiver_delays_m``), as
        :func:`soundgeom.solvers.calibrate` takes it: "auto" (default) kept when the
        criterion says they pay and the data determine them, True always, False never.

    Returns
    -------
    SolveResult

    Raises
    ------
    InputError
        Unreadable or invalid matrix, bad options, too few receivers or senders.
    SolveError
        The data cannot be solved (e.g. :class:`soundgeom.errors.DegenerateError`).
    """
    from soundgeom.solvers import calibrate
    from soundgeom.solvers.toa import diagnose_lower_dim

    if model not in ("toa", "tdoa"):
        raise InputError(f"model must be 'toa' or 'tdoa', got {model!r}")
    rows = cols = None
    if isinstance(matrix, (str, Path)):
        source = "<stdin>" if str(matrix) == "-" else str(matrix)
        M, rows, cols = read_matrix(Path(matrix))
    else:
        source = "array"
        M = np.array(matrix, dtype=float)
    if transpose:
        M, rows, cols = M.T, cols, rows
    check_matrix(M, f"soundgeom solve {model}", name="D" if model == "toa" else "Z",
                 missing=True, nonnegative=model == "toa")  # fmt: skip
    c = float(speed_of_sound)
    if not (math.isfinite(c) and c > 0):
        raise InputError(f"speed of sound must be a positive number of m/s, got {c}")
    g = calibrate(M, model, dim=dim, receiver_dim=receiver_dim, sigma=sigma, seed=seed,
                  latency=latency, receiver_delays=receiver_delays)  # fmt: skip
    notes: list[str] = []
    if model == "toa" and g.receiver_dim == 2 and dim == 3 and np.isfinite(M).all():
        hint = diagnose_lower_dim(M, 2)  # e.g. a near-degenerate receiver plane
        if hint:
            notes.append(hint)
    if g.metadata.get("rotation_undetermined"):
        notes.append(g.metadata["rotation_undetermined"])
    frac = g.metadata.get("inlier_fraction", 1.0)
    if frac < LOW_INLIERS:
        notes.append(
            f"only {100 * frac:.0f} % of the entries fit the model: the data may span more "
            f"dimensions than --dim {dim}, be very noisy, or hold many outliers"
        )
    for n in notes:
        log.warning("warning: %s", n)
    mc = g.metadata.get("model_choice", {})
    how = "given" if mc.get("forced") else "chosen by the information criterion"
    solver = (
        f"solvers.calibrate: {g.model} ({how}); {model}.calibrate "
        f"({g.metadata.get('minimal_problem', '')} RANSAC + bundle adjustment)"
    )
    g = g.padded(3) if g.dim < 3 else g
    g.receiver_names = rows if rows and len(rows) == g.m else [f"mic{i + 1}" for i in range(g.m)]
    kind = "spk" if model == "toa" else "event"
    g.sender_names = cols if cols and len(cols) == g.n else [f"{kind}{j + 1}" for j in range(g.n)]
    for n in undetermined_warnings(g):
        log.warning("warning: %s", n)
        notes.append(n)
    g.metadata.update({"input": source, "soundgeom": __version__, "warnings": notes})
    if model == "toa":
        g.metadata["note"] = g.metadata.get("rotation_undetermined") or (
            "each sender is determined up to its mirror image in the receiver subspace"
        )
    emission = None if g.offsets is None else g.offsets / c
    res = SolveResult(g, M, model, solver, notes, emission)
    if out is not None:
        out = Path(out)
        sender_kind = "speaker" if model == "toa" else "clap"
        extra = {} if emission is None else {
            "speed_of_sound": c,
            "emission_s": dict(zip(g.sender_names, emission.tolist(), strict=True)),
        }  # fmt: skip
        with staged_dir(out) as tmp:
            write_positions(tmp / "positions.csv", g, receiver_kind="mic",
                            sender_kind=sender_kind, emission_s=emission)  # fmt: skip
            write_text(tmp / "geometry.json", geometry_json(g, **extra))
        res.out = out
    return res


def _model_matrix(g: Geometry, model: str) -> np.ndarray:
    """The fitted model of the matrix, metres: distances or TDOA, plus the latency and the
    receiver delays when kept."""
    Mhat = (g.distances() if model == "toa" else g.tdoa()) + (g.latency_m or 0.0)
    if g.receiver_delays_m is not None:
        Mhat = Mhat + np.asarray(g.receiver_delays_m, float)[:, None]
    return Mhat


def undetermined_nodes(g: Geometry) -> tuple[str, ...]:
    """``"name: reason"`` per node that is NaN or flagged."""
    out = []
    for pts, names, flags in (
        (g.receivers, g.receiver_names, g.receiver_flags),
        (g.senders, g.sender_names, g.sender_flags),
    ):
        for i in range(len(pts)):
            flag = flags[i] if flags else ""
            nan = not np.isfinite(pts[i]).all()
            if flag or nan:
                name = names[i] if names else str(i + 1)
                out.append(f"{name}: {flag or 'undetermined (no position)'}")
    return tuple(out)


def undetermined_warnings(g: Geometry) -> list[str]:
    """One warning per node without a position (NaN), naming it and why."""
    out = []
    for pts, names, flags, kind in (
        (g.receivers, g.receiver_names, g.receiver_flags, "receiver"),
        (g.senders, g.sender_names, g.sender_flags, "sender"),
    ):
        for i in np.flatnonzero(~np.isfinite(pts).all(axis=1)):
            name = names[i] if names else f"{kind} {i + 1}"
            why = flags[i] if flags and flags[i] else "its observations do not determine it"
            out.append(f"{name} has no position ({why})")
    return out
