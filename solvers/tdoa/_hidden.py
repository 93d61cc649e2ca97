"""Hidden-variable eigenvalue machinery of the fast polynomial offset solvers.

Shared by :mod:`solvers.tdoa.offsets_7r6s` and :mod:`solvers.tdoa.offsets_5r6s`, one file
per minimal problem as in PoseLib. The derivation (checked in ``tests/test_tdoa_fast.py``):

With the gauge of the doubly compacted matrix (``A, B, c = abc(Z)``, see
:mod:`solvers.tdoa.homotopy`), column ``k`` of ``Ft`` is ``c_k = w_k(t) + B_k o_{k+1}`` with
``w_k(t) = A_k + c t`` and ``t = o_0``, and ``rank Ft <= K`` at the true offsets. Take the
first ``K`` columns as a basis of the column space. Column ``j >= K`` lies in it for *some*
``o_{j+1}`` exactly when

    rank [c_1 - w_j, ..., c_K - w_j, B_j, w_j(t)] <= K + 1,

which eliminates ``o_{j+1}``. Because ``c_k - w_j = A_k - A_j + B_k o_{k+1}`` does not depend
on ``t``, every ``(K + 2)``-minor of that matrix is *multilinear* in ``(o_1, ..., o_K, t)``;
its coefficients follow exactly from its values on the ``{0, 1}`` grid (Möbius transform).
Hiding ``t``, the minors (times a few monomials where they are too few) form a pencil
``(M0 + t M1) v = 0`` over monomials ``v`` of ``(o_1, ..., o_K)``: the true ``t`` are among
its eigenvalues and ``v`` its eigenvector. Extraneous eigenvalues (where the basis columns
are themselves dependent, or from the projection of a rectangular pencil) are removed by
checking the rank of the complete ``Ft``.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

from .._input import centre_columns, check_matrix
from ..errors import DegenerateError, InputError
from .homotopy import abc, newton_bilinear

__all__ = ["minor_coefficients", "solve_hidden", "solve_hidden_retry"]

#: Relative imaginary part below which an eigenvalue counts as real.
REAL_TOL = 1e-6
#: Largest relative singular value beyond K of Ft accepted for a solution.
RANK_TOL = 1e-9
#: Relative smallest singular value of the pencil below which an instance is degenerate.
SINGULAR_TOL = 1e-9
#: Spread (normalised units) below which two columns / rows differ only by a constant.
SAME_TOL = 1e-9
#: Shift of the hidden variable in the eigenvalue problem (any generic value, normalised units).
SHIFT = 0.4142
#: Relative distance below which two solutions are one.
DUP_TOL = 1e-5


@functools.lru_cache(maxsize=8)
def _mobius_matrix(k: int) -> np.ndarray:
    """Inverse of the evaluation matrix of multilinear polynomials on {0,1}^k (transposed)."""
    W = np.array([[1.0]])
    for _ in range(k):
        W = np.kron(W, np.array([[1.0, 0.0], [-1.0, 1.0]]))
    return W.T


@functools.lru_cache(maxsize=8)
def _bits(k: int) -> np.ndarray:
    """Exponent vectors of the 2^k multilinear monomials, row-major order (2^k, k) bool."""
    return np.array(list(itertools.product((0, 1), repeat=k)), dtype=bool)


def _mobius(C: np.ndarray, k: int) -> np.ndarray:
    """Values of multilinear polynomials on {0,1}^k (the last k axes) -> their coefficients."""
    shape = C.shape
    return (C.reshape(*shape[:-k], 2**k) @ _mobius_matrix(k)).reshape(shape)


def minor_coefficients(A: np.ndarray, B: np.ndarray, c: np.ndarray, K: int) -> np.ndarray:
    """Coefficients of the eliminating minors, multilinear in ``(o_1..o_K, t)``.

    Parameters
    ----------
    A, B : ndarray, shape (N, r, q)
        Coefficients of ``Ft`` (``r = m - 1`` rows, ``q = n - 1`` columns).
    c : ndarray, shape (N, r)
    K : int
        Rank (dimension).

    Returns
    -------
    ndarray, shape (N, E, 2, ..., 2) with K + 1 axes of size 2
        ``C[..., a_1, ..., a_K, b]`` is the coefficient of ``o_1^a_1 ... o_K^a_K t^b`` of each
        of the ``E = (q - K) * C(r, K + 2)`` minors.
    """
    N, r, q = A.shape
    rowsets = np.array(list(itertools.combinations(range(r), K + 2)))  # (R, K + 2)
    g = np.array(list(itertools.product((0.0, 1.0), repeat=K + 1)))  # (G, K + 1)
    Aj = np.swapaxes(A[:, :, K:], 1, 2)[:, :, None, :, None]  # (N, J, 1, r, 1)
    Bj = np.swapaxes(B[:, :, K:], 1, 2)[:, :, None, :, None]
    basis = A[:, None, None, :, :K] - Aj + B[:, None, None, :, :K] * g[None, None, :, None, :K]
    last = Aj + c[:, None, None, :, None] * g[None, None, :, None, K:]
    J = q - K
    Mt = np.concatenate(
        [basis, np.broadcast_to(Bj, (N, J, len(g), r, 1)), last], axis=4
    )  # (N, J, G, r, K + 2)
    vals = np.linalg.det(Mt[:, :, :, rowsets, :])  # (N, J, G, R)
    vals = np.moveaxis(vals, 3, 2).reshape((N, J * len(rowsets)) + (2,) * (K + 1))
    return _mobius(vals, K + 1)


@functools.lru_cache(maxsize=8)
def _pencil_layout(K: int, shifts: tuple[tuple[int, ...], ...]):
    """Scatter matrix (2^K, len(shifts) * cols) from the multilinear terms of a minor to the
    pencil columns (one block per shift), and the columns of 1, o_1, ..., o_K."""
    terms = list(itertools.product((0, 1), repeat=K))
    mons = sorted({tuple(a + b for a, b in zip(e, s)) for e in terms for s in shifts})
    mons.sort(key=lambda e: (sum(e), e))
    col = {e: i for i, e in enumerate(mons)}
    S = np.zeros((len(shifts), len(terms), len(mons)))
    for si, s in enumerate(shifts):
        for ti, e in enumerate(terms):
            S[si, ti, col[tuple(a + b for a, b in zip(e, s))]] = 1.0
    unit = [col[(0,) * K]] + [col[tuple(int(i == k) for i in range(K))] for k in range(K)]
    return S, unit


def _pencil(C: np.ndarray, K: int, shifts: tuple[tuple[int, ...], ...]):
    """Pencil (M0, M1) over monomials of o_1..o_K from coefficients C (N, E, 2.., 2).

    Every equation is multiplied by each exponent vector of ``shifts``; columns are the
    monomials that occur, in a fixed order. Returns M0, M1 (N, rows, cols) and the
    column index of the monomials 1, o_1, ..., o_K.
    """
    N, E = C.shape[:2]
    S, unit = _pencil_layout(K, tuple(shifts))
    Cf = C.reshape(N, 1, E, 2**K, 2)  # term index = row-major order of the exponents
    M = np.einsum("nset,stc->nsec", np.broadcast_to(Cf[..., 0], (N, len(S), E, 2**K)), S)
    M1 = np.einsum("nset,stc->nsec", np.broadcast_to(Cf[..., 1], (N, len(S), E, 2**K)), S)
    cols = S.shape[2]
    return M.reshape(N, -1, cols), M1.reshape(N, -1, cols), unit


@functools.lru_cache(maxsize=8)
def _projection(rows: int, cols: int) -> np.ndarray:
    """A fixed Gaussian (rows, cols) matrix (reproducible)."""
    return np.random.default_rng(1000 * rows + cols).normal(size=(rows, cols))


def _eig_pencil(M0: np.ndarray, M1: np.ndarray):
    """Finite eigenpairs of the (possibly rectangular) pencils M0 + t M1 (N, r, c)."""
    _N, r, cdim = M0.shape
    if r > cdim:  # a fixed random projection to a square pencil (extra eigenvalues are
        # filtered later by the rank check)
        Q = _projection(cdim, r)
        M0, M1 = Q @ M0, Q @ M1
    # (M0 + a M1)^-1 M1 v = -1 / (t - a) v with an arbitrary fixed shift a (generic for
    # random data; no infinite eigenvalues; a singular instance is handled below)
    a = SHIFT
    Ma = M0 + a * M1
    try:
        X = np.linalg.solve(Ma, M1)
    except np.linalg.LinAlgError:  # a singular instance: solve one by one, NaN for it
        X = np.full(M1.shape, np.nan)
        for i in range(len(M1)):
            try:
                X[i] = np.linalg.solve(Ma[i], M1[i])
            except np.linalg.LinAlgError:
                pass
    ok = np.isfinite(X).all(axis=(1, 2))
    lam = np.full(X.shape[:2], np.nan, dtype=complex)
    V = np.full(X.shape, np.nan, dtype=complex)
    if ok.any():
        lam[ok], V[ok] = np.linalg.eig(X[ok])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = a - 1.0 / lam
    return t, V


def _lsq(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched least squares ``argmin |L x - b|`` for L (P, r, k), b (P, r) -> (P, k)."""
    Lt = np.swapaxes(L, 1, 2)
    try:
        return np.linalg.solve(Lt @ L, Lt @ b[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a degenerate (extraneous) candidate somewhere
        return (np.linalg.pinv(L) @ b[..., None])[..., 0]


def _finish(A, B, c, t, x, K):
    """All offsets (N, n) from t = o_0 and the basis offsets x (N, K) by least squares."""
    N, _r, q = A.shape
    o = np.zeros((N, q + 1), dtype=t.dtype)
    o[:, 0] = t
    o[:, 1 : K + 1] = x
    Cb = A[:, :, :K] + B[:, :, :K] * x[:, None, :] + c[:, :, None] * t[:, None, None]
    for j in range(K, q):
        wj = A[:, :, j] + c * t[:, None]
        L = np.concatenate([Cb, B[:, :, j : j + 1]], axis=2)  # (N, r, K + 1)
        o[:, j + 1] = -_lsq(L, wj)[:, K]
    return o


def _monomials(x: np.ndarray) -> np.ndarray:
    """Multilinear monomials of x (P, k) (row-major exponent order) and their partial
    derivatives: array (k + 1, P, 2^k), values first."""
    k = x.shape[1]
    E = _bits(k)
    X = np.where(E[None], x[:, None, :], 1.0)  # (P, 2^k, k)
    out = [X.prod(axis=2)]
    for d in range(k):
        Xd = X.copy()
        Xd[:, :, d] = E[:, d]
        out.append(Xd.prod(axis=2))
    return np.stack(out)


def _newton(C: np.ndarray, x: np.ndarray, iters: int = 1) -> np.ndarray:
    """Gauss–Newton polish of x = (o_1..o_K, t) (P, K + 1) on the minors C (P, E, 2, ...)."""
    P, E = C.shape[:2]
    Cf = C.reshape(P, E, -1)
    for _ in range(iters):
        FJ = np.einsum("peg,kpg->pek", Cf, _monomials(x))  # values, then the Jacobian
        f, J = FJ[:, :, 0], FJ[:, :, 1:]
        dx = _lsq(J, f)
        x = x - np.where(np.isfinite(dx), dx, 0.0)
    return x


def _singular(M0: np.ndarray, M1: np.ndarray) -> np.ndarray:
    """Instances (N,) bool whose pencil M0 + t M1 is rank deficient at every t.

    Then the rank condition holds on a whole family of offsets (coplanar receivers or
    senders, two senders at one place, ...): the minimal problem is degenerate. Generic
    instances have a relative smallest singular value above ~1e-4, degenerate ones below
    ~1e-11 (measured on 200 random instances of each kind: generic >= 8e-5, coplanar or
    coincident <= 5e-12; ``tests/test_tdoa_fast.py`` checks that degenerate ones are
    reported); two values of t are tried.
    """
    sing = np.ones(len(M0), dtype=bool)
    for t in (0.37, -1.3):
        idx = np.nonzero(sing)[0]
        if len(idx) == 0:
            break
        sv = np.linalg.svd(M0[idx] + t * M1[idx], compute_uv=False)
        sing[idx] = sv[:, -1] <= SINGULAR_TOL * np.maximum(sv[:, 0], 1e-300)
    return sing


def _coincident(Zn: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Instances (N,) with two senders (columns differing by a constant) or two receivers
    (rows differing by a constant) at one place, and a description of each."""
    N = len(Zn)
    found = np.zeros(N, dtype=bool)
    what = [""] * N
    for axis, name in ((1, "senders"), (2, "receivers")):
        X = Zn if axis == 1 else np.swapaxes(Zn, 1, 2)  # (N, k, p): pairs along the last axis
        D = X[:, :, :, None] - X[:, :, None, :]
        spread = D.max(axis=1) - D.min(axis=1)  # (N, p, p)
        p = spread.shape[1]
        iu = np.triu_indices(p, 1)
        close = spread[:, iu[0], iu[1]] <= SAME_TOL
        for b in np.nonzero(close.any(axis=1) & ~found)[0]:
            k = int(np.argmax(close[b]))
            found[b] = True
            what[b] = f"{name} {iu[0][k] + 1} and {iu[1][k] + 1} are at one place"
    return found, what


def solve_hidden(
    Z: np.ndarray, K: int, shifts: tuple[tuple[int, ...], ...]
) -> tuple[list[list[np.ndarray]], np.ndarray]:
    """All real offsets of each complete minimal matrix Z (N, m, n) by the hidden pencil.

    Parameters
    ----------
    Z : ndarray, shape (N, m, n)
        TDOA matrices, metres, complete.
    K : int
        Dimension.
    shifts : tuple of exponent tuples
        Monomials that multiply every minor (``((0,)*K,)`` when the minors alone determine
        the pencil).

    Returns
    -------
    list (length N) of lists of ndarray (n,)
        Every real solution of each instance, metres, without duplicates (none for a
        degenerate instance).
    degenerate : ndarray of bool, shape (N,)
        Instances whose rank condition does not determine the offsets.
    """
    Z = np.asarray(Z, dtype=float)
    Nb, _m, _n = Z.shape
    # each sender's column centred (an exact shift of its offset, which keeps the pencil
    # well conditioned when the offsets dwarf the geometry), one scale per instance
    Zn, mu, s = centre_columns(Z)
    A, B, c = abc(Zn)
    C = minor_coefficients(A, B, c, K)
    scale = np.abs(C).reshape(Nb, C.shape[1], -1).max(axis=2)
    C = C / np.maximum(scale, 1e-300).reshape((Nb, C.shape[1]) + (1,) * (K + 1))
    M0, M1, unit = _pencil(C, K, shifts)
    degenerate = _singular(M0, M1) | _coincident(Zn)[0]
    t, V = _eig_pencil(M0, M1)  # (N, d), (N, d, d)
    v0 = V[:, unit[0], :]  # (N, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = V[:, unit[1:], :] / v0[:, None, :]  # (N, K, d)
    real = np.isfinite(t) & np.isfinite(x).all(axis=1)
    real &= np.abs(t.imag) <= REAL_TOL * (1 + np.abs(t.real))
    real &= ~degenerate[:, None]
    inst, k = np.nonzero(real)
    out: list[list[np.ndarray]] = [[] for _ in range(Nb)]
    if len(inst) == 0:
        return out, degenerate
    xt = np.concatenate([x[inst, :, k].real, t[inst, k].real[:, None]], axis=1)
    xt = _newton(C[inst], xt)
    o = _finish(A[inst], B[inst], c[inst], xt[:, K], xt[:, :K], K)
    o, res = newton_bilinear(A[inst], B[inst], c[inst], o, K)
    good = np.isfinite(o).all(axis=1) & (res <= RANK_TOL)
    # best-fitting first; an extraneous eigenvalue near a true one polishes onto it
    kept: list[list[np.ndarray]] = [[] for _ in range(Nb)]  # normalised units
    for i in np.lexsort((res, inst)):
        if not good[i]:
            continue
        b, on = inst[i], o[i].real
        if all(np.abs(on - u).max() > DUP_TOL * (1 + np.abs(on).max()) for u in kept[b]):
            kept[b].append(on)
            out[b].append(on * s[b] + mu[b])
    return out, degenerate


def solve_hidden_retry(
    Z: np.ndarray,
    size: tuple[int, int],
    K: int,
    shifts: tuple[tuple[int, ...], ...],
    *,
    strict: bool = False,
) -> list[list[np.ndarray]]:
    """:func:`solve_hidden` with shape checks; instances without a solution are solved
    again with the senders 1.. rotated (another basis of the column space).

    Parameters
    ----------
    Z : ndarray, shape (N, m, n)
        TDOA matrices, metres.
    size : (m, n)
        The minimal size the solver is for.
    K, shifts
        As in :func:`solve_hidden`.
    strict : bool
        Raise :class:`~solvers.errors.DegenerateError` for a degenerate instance (the
        single-instance entry points) instead of returning no solution for it.
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 3 or Z.shape[1:] != tuple(size):
        raise InputError(
            f"Z must have shape (N, {size[0]}, {size[1]}) "
            f"({size[0]} receivers x {size[1]} senders), got {Z.shape}"
        )
    Z = check_matrix(Z, f"solve_offsets_{size[0]}r{size[1]}s", ndim=3)
    out, degenerate = solve_hidden(Z, K, shifts)
    if strict and degenerate.any():
        same, what = _coincident(centre_columns(Z)[0])
        if same.any():
            raise DegenerateError(
                f"degenerate {size[0]}r/{size[1]}s TDOA matrix: {what[int(np.argmax(same))]} "
                "(their columns or rows differ by a constant)"
            )
        flat = "coplanar" if K == 3 else "collinear"
        raise DegenerateError(
            f"degenerate {size[0]}r/{size[1]}s TDOA matrix: the rank-{K} condition holds for a "
            f"whole family of offsets, so it cannot determine them — the receivers or the "
            f"senders are {flat} (or two senders coincide)"
            + ("; for microphones in a plane use receiver_dim=2" if K == 3 else "")
        )
    n = size[1]
    redo = [b for b, sols in enumerate(out) if not sols and not degenerate[b]]
    if redo:
        perm = np.concatenate([[0], np.roll(np.arange(1, n), -K)])
        inv = np.argsort(perm)
        again, _ = solve_hidden(Z[redo][:, :, perm], K, shifts)
        for b, sols in zip(redo, again, strict=True):
            out[b] = [w[inv] for w in sols]
    return out
