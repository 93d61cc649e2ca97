"""Input checks at the boundary of the public solvers (one place for all of them).

Every public solver entry validates its measurement matrix once, before any factorization:
a non-finite entry where none is allowed, or a magnitude beyond :data:`MAX_ABS`, raises
:class:`~soundgeom.solvers.errors.InputError` naming the entry, in one O(m n) pass (no SVD
ever sees such a matrix: LAPACK does not return on some overflowing inputs).

Also the exact column shift of TDOA matrices (:func:`centre_columns`), shared by every
offset solver: ``z_ij -> z_ij - mu_j`` maps the offsets ``o_j -> o_j - mu_j`` exactly, so
the solvers work on numbers at the scale of the geometry however long the recording.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["MAX_ABS", "centre_columns", "check_dim", "check_entries", "check_matrix"]

#: Largest accepted |entry| of a distance or TDOA matrix, metres. 1e12 m is 92 years of
#: sound travel at 343 m/s (an hour of recording is ~1.2e6 m), so anything beyond is a
#: placeholder value or a unit error. Up to it the solvers stay exact enough: the spacing of
#: doubles there is 1.2e-4 m (after the column shift of the TDOA solvers a room is still
#: resolved to 0.1 mm), and the fourth powers that appear in the compacted matrices (1e48)
#: are far from overflow (1e308). Beyond ~1e154 squares overflow and the SVD can hang.
MAX_ABS = 1e12


def check_dim(dim: int, name: str = "dim") -> int:
    """An integer dimension >= 1 (``bool`` is rejected)."""
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise InputError(f"{name} must be an integer >= 1, got {dim!r}")
    return int(dim)


def check_entries(
    M: np.ndarray,
    dim: int,
    receiver_dim: int | None,
    extra: int,
    *,
    tdoa: bool,
    what: str,
    nodes: str,
    hint: str = "",
) -> None:
    """Refuse a fit with more unknowns than observed entries (a robust solver's boundary).

    The unknowns: ``p`` coordinates per receiver (``p = receiver_dim`` or ``dim``), ``dim``
    per sender (``dim + 1`` with TDOA offsets), ``extra`` model parameters (latencies,
    delays, device clocks), minus the rigid gauge ``p (p + 1) / 2``.

    Parameters
    ----------
    M : ndarray, shape (m, n)
        The measurements, metres (NaN missing).
    dim, receiver_dim : int, int or None
        Dimension of the space and of the receivers (None: ``dim``).
    extra : int
        Model parameters beyond the nodes.
    tdoa : bool
        Senders carry an offset.
    what, nodes, hint : str
        The message: ``too few entries to estimate {what}: N observed entries for U unknowns
        ({nodes}){hint}``.

    Raises
    ------
    InputError
        When the observed entries do not exceed the unknowns.
    """
    m, n = M.shape
    pr = receiver_dim or dim
    obs = int(np.isfinite(M).sum())
    unknowns = pr * m + (dim + int(tdoa)) * n + extra - pr * (pr + 1) // 2
    if obs <= unknowns:
        raise InputError(
            f"too few entries to estimate {what}: {obs} observed entries for {unknowns} "
            f"unknowns ({nodes}){hint}"
        )


def check_matrix(
    M: np.ndarray,
    entry: str,
    *,
    name: str = "Z",
    ndim: int = 2,
    missing: bool = False,
    nonnegative: bool = False,
    calibrate: str = "solvers.tdoa.calibrate",
) -> np.ndarray:
    """Validate a measurement matrix (metres) at a solver boundary; return it as floats.

    Parameters
    ----------
    M : array_like, shape (m, n) (or (N, m, n) with ``ndim=3``)
        Distances or TDOA values, metres.
    entry : str
        The public function, named in every message (e.g. ``"solve_offsets"``).
    name : str
        Name of the matrix in the messages ("Z", "D", "M").
    ndim : int
        2 for one matrix, 3 for a stack.
    missing : bool
        NaN marks a missing entry and is allowed (infinite values never are).
    nonnegative : bool
        Reject negative entries (distances).
    calibrate : str
        The robust solver suggested for missing data.

    Returns
    -------
    ndarray of float, the shape of ``M``

    Raises
    ------
    InputError
        Wrong number of axes, NaN (unless ``missing``), infinite entries, ``|entry| >
        MAX_ABS``, or a negative entry (with ``nonnegative``).
    """
    M = np.asarray(M, dtype=float)
    if M.ndim != ndim:
        shape = "(m, n)" if ndim == 2 else "(N, m, n)"
        raise InputError(
            f"{entry}: {name} must have shape {shape}, got an array of shape {M.shape}"
        )
    if M.size == 0:
        return M
    lo, hi = np.fmin.reduce(M, axis=None), np.fmax.reduce(M, axis=None)  # NaN ignored
    fine = bool(-MAX_ABS <= lo and hi <= MAX_ABS) and not (nonnegative and lo < 0)
    if fine and (missing or not np.isnan(M).any()):
        return M  # the common case
    nan = np.isnan(M)
    if nan.any() and not missing:
        raise InputError(
            f"{entry}: {name} has missing entries (NaN): this solver needs a complete matrix; "
            f"use {calibrate} for missing data"
        )
    inf = np.isinf(M)
    if inf.any():
        at = tuple(int(i) for i in np.argwhere(inf)[0])
        raise InputError(
            f"{entry}: {name} has infinite entries (first at index {at})"
            + ("; use NaN for missing ones" if missing else "")
        )
    big = np.abs(np.where(nan, 0.0, M)) > MAX_ABS
    if big.any():
        at = tuple(int(i) for i in np.argwhere(big)[0])
        raise InputError(
            f"{entry}: {name}{list(at)} = {M[at]:.3g} m is beyond {MAX_ABS:.0e} m (92 years of "
            "sound travel): a placeholder or a unit error, not a measurement; remove it "
            + ("(NaN marks a missing entry)" if missing else "or use a robust calibrate")
        )
    if nonnegative and lo < 0:
        at = tuple(int(i) for i in np.argwhere(M < 0)[0])
        raise InputError(f"{entry}: {name} has negative distances (first {name}{list(at)})")
    return M  # every entry missing


def centre_columns(
    Z: np.ndarray, *, scale: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact per-column shift (and one scale) of TDOA matrices: ``Zn = (Z - mu_j) / s``.

    ``z_ij - mu_j = ||r_i - s_j|| + (o_j - mu_j)``: subtracting a constant from a column
    shifts that sender's offset by the same constant and changes nothing else, so a solver
    run on ``Zn`` returns offsets ``o'`` with ``o = s o' + mu`` (positions scale by ``s``).
    ``mu_j`` is the column mean and ``s`` the RMS of the shifted entries: the numbers the
    solvers square stay at the scale of the geometry for offsets of any size (a recording
    of an hour has offsets of ~1e6 m; without the shift the linear offset solver loses all
    precision there). The mean is taken of the differences to the column minimum, which
    are exact (two doubles within a factor 2 of each other subtract exactly), so ``Z + c``
    and ``Z`` give the same ``Zn`` bit for bit whenever ``Z + c`` is itself exact. (Not
    the minimum itself: a receiver nearest to every sender would get a zero row, which
    makes the linear offset system singular.)

    Parameters
    ----------
    Z : ndarray, shape (..., m, n)
        Complete TDOA matrices, metres (a stack of instances is shifted one by one).
    scale : bool
        Also divide by ``s`` (False: ``s = 1``).

    Returns
    -------
    Zn : ndarray, shape (..., m, n)
    mu : ndarray, shape (..., n)
        Column means, metres.
    s : ndarray, shape (...)
        Scale, metres (1 when the shifted matrix is zero or ``scale`` is False).
    """
    Z = np.asarray(Z, dtype=float)
    lo = Z.min(axis=-2)
    D = Z - lo[..., None, :]  # exact once the shift exceeds the geometry
    mean = D.mean(axis=-2)
    Zc = D - mean[..., None, :]
    mu = lo + mean
    if not scale:
        return Zc, mu, np.ones(Z.shape[:-2])
    s = np.sqrt(np.mean(Zc**2, axis=(-2, -1)))
    s = np.where(s > 0, s, 1.0)
    return Zc / s[..., None, None], mu, s
