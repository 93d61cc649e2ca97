"""Fast minimal solver for the 3-D 6r/8s TDOA offset problem (14 complex solutions).

The rank-3 condition on the 5 x 7 doubly compacted matrix (see :mod:`solvers.tdoa.homotopy`)

    Ft[:, k] = A[:, k] + B[:, k] o_{k+1} + c o_0,        k = 0..6,

is reduced to one 20 x 20 eigenvalue problem in the hidden variable ``t = o_0``:

1. A Householder reflection ``T`` with ``T c = alpha e_1`` confines ``o_0`` to the first row:
   ``T Ft = [a1 + b1 o + alpha t 1^T; G]`` with ``G[:, k] = a_k + b_k o_{k+1}`` (4 x 7).
2. ``rank G <= 3`` means a left null vector ``y`` (in P^3) with ``y^T G = 0``, so
   ``o_{k+1} = -(y . a_k) / (y . b_k)``: the seven column offsets are rational in ``y``.
3. ``rank T Ft <= 3`` then needs a second left null vector ``(1, w)``. Multiplying column
   ``k`` by ``y . b_k`` gives seven equations linear in ``(y, pi)``, ``pi = w ^ y`` (the
   Plücker vector of the line through ``w`` and ``y``, 6 coordinates, free of the gauge
   ``w -> w + mu y``):

       g_k . y + t' (b_k . y) + sigma_k . pi = 0,
       g_k = a1_k b_k - b1_k a_k,   sigma_k = a_k ^ b_k,   t' = alpha t.

4. Six of them give ``pi = (P0 + t' P1) y``; the seventh (the left null vector of the
   ``sigma`` rows) is one linear equation ``(l0 + t' l1) . y = 0``; and ``pi`` must contain
   ``y``: ``y ^ pi = 0``, four quadrics in ``y`` affine in ``t'``.
5. The Macaulay matrix of degree 3 (the linear equation times the 10 quadratic monomials,
   the quadrics times the 4 variables: 26 rows over the 20 cubic monomials of ``y``) is a
   pencil ``M0 + t' M1`` that drops rank exactly at the 14 solutions (checked numerically
   against the homotopy solver in ``tests/test_tdoa_6r8s.py``). The eigenvalues of
   ``-M1^+ M0`` (20 x 20) contain them plus 6 spurious ones; ``y`` is read from the
   eigenvector, the offsets from step 2, and every real candidate is polished by Newton on
   the square bilinear system of :mod:`solvers.tdoa.homotopy` and kept only when the rank
   condition holds to working precision.

Everything is computed on the normalised matrix of :func:`solvers._input.centre_columns`
(an exact per-sender shift of the offsets, then a scale) and mapped back.
"""

from __future__ import annotations

import itertools

import numpy as np

from .._input import centre_columns, check_matrix
from ..errors import DegenerateError, InputError
from .homotopy import abc, newton_bilinear

__all__ = ["solve_offsets_6r8s", "solve_offsets_6r8s_batch"]

M_RX, N_TX = 6, 8

#: Relative imaginary part of an eigenvalue below which a candidate is tried as real.
IMAG_TOL = 1e-5
#: Relative rank residual (singular values 4 and 5 over the first) of an accepted solution.
RANK_TOL = 1e-11
#: Largest accepted normalised offset: beyond it a candidate is a root near infinity (one
#: ``y . b_k`` ~ 0), whose relative rank residual is small only because one column is huge.
MAX_OFFSET = 1e6
#: Relative smallest singular value of the pencil below which an instance is degenerate.
SINGULAR_TOL = 1e-13
#: Newton steps on every real candidate.
NEWTON_STEPS = 3
#: Relative distance (normalised units) below which two solutions are one.
DEDUP_TOL = 1e-7

_PAIRS = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
_TRIPLES = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]


def _exponents(deg: int) -> list[tuple[int, ...]]:
    return [e for e in itertools.product(range(deg + 1), repeat=4) if sum(e) == deg]


def _build_map() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear map from (l (4), P (6 x 4)) to the 26 x 20 Macaulay matrix, and index tables."""
    m2, m3 = _exponents(2), _exponents(3)
    col = {e: i for i, e in enumerate(m3)}
    unit = np.eye(4, dtype=int)

    def mono(*idx: int) -> int:
        return col[tuple(unit[list(idx)].sum(axis=0))]

    pair = {p: i for i, p in enumerate(_PAIRS)}
    out = np.zeros((28, 26, 20))
    for row, e in enumerate(m2):  # (l . y) * y^e
        for p in range(4):
            out[p, row, col[tuple(np.add(e, unit[p]))]] += 1.0
    row = len(m2)
    for i, j, k in _TRIPLES:  # (y ^ pi)_{ijk} = y_i pi_jk - y_j pi_ik + y_k pi_ij, times y_v
        for v in range(4):
            for sign, lead, (u, w) in ((1, i, (j, k)), (-1, j, (i, k)), (1, k, (i, j))):
                for r in range(4):
                    out[4 + 4 * pair[(u, w)] + r, row, mono(lead, r, v)] += sign
            row += 1
    cube = np.array([mono(j, j, j) for j in range(4)])
    # y_i y_j^2 for every j (rows) and i (columns)
    ratio = np.array([[mono(i, j, j) for i in range(4)] for j in range(4)])
    return out.reshape(28, 26 * 20), cube, ratio


_MAP, _CUBE, _RATIO = _build_map()
_PI, _PJ = np.array(_PAIRS).T


def _coefficients(Z: np.ndarray):
    """A (N,5,7), B (N,5,7), c (N,5) of the compacted matrix (:func:`homotopy.abc`)."""
    return abc(Z)


def _pencil(A, B, c):
    """Macaulay pencil M0 + t' M1 (N, 26, 20) and the data to read offsets from ``y``."""
    N = A.shape[0]
    # 1. Householder reflection T c = alpha e_1
    nc = np.linalg.norm(c, axis=1)
    sgn = np.where(c[:, 0] >= 0, 1.0, -1.0)
    alpha = -sgn * nc
    v = c.copy()
    v[:, 0] -= alpha
    vv = np.einsum("ni,ni->n", v, v)
    w = v * (2.0 / np.where(vv > 0, vv, 1.0))[:, None]
    AB = np.concatenate([A, B], axis=2)  # (N, 5, 14)
    TAB = AB - w[:, :, None] * (v[:, None, :] @ AB)
    a1, b1 = TAB[:, 0, :7], TAB[:, 0, 7:]
    a, b = TAB[:, 1:, :7], TAB[:, 1:, 7:]
    # 3. the seven equations g_k . y + t' b_k . y + sigma_k . pi = 0
    g = a1[:, None, :] * b - b1[:, None, :] * a  # (N, 4, 7)
    sig = a[:, _PI] * b[:, _PJ] - a[:, _PJ] * b[:, _PI]  # (N, 6, 7)
    # 4. pi from six of them, one linear equation in y from the left null vector
    Q, R = np.linalg.qr(np.swapaxes(sig, 1, 2), mode="complete")  # (N,7,7), (N,7,6)
    q = Q[:, :, 6]
    lin0 = np.einsum("nik,nk->ni", g, q)
    lin1 = np.einsum("nik,nk->ni", b, q)
    rhs = np.einsum("nki,njk->nij", Q[:, :, :6], np.concatenate([g, b], axis=1))  # (N,6,8)
    P = -np.linalg.solve(R[:, :6], rhs)
    p = np.empty((N, 2, 28))
    p[:, 0, :4], p[:, 1, :4] = lin0, lin1
    p[:, :, 4:] = np.swapaxes(P.reshape(N, 6, 2, 4), 1, 2).reshape(N, 2, 24)
    M = (p @ _MAP).reshape(N, 2, 26, 20)
    return M[:, 0], M[:, 1], alpha, a, b


def _candidates(A, B, c):
    """Real eigenvalue candidates: instance index (C,), normalised offsets (C, 8)."""
    M0, M1, alpha, a, b = _pencil(A, B, c)
    # 5. eigenvalues of -M1^+ M0
    Q1, R1 = np.linalg.qr(M1)
    # A singular pencil (coplanar receivers or senders) has M(t) v(t) = 0 for a polynomial
    # v(t), so M1 (its leading coefficient) is singular: the diagonal of R1 shows it.
    d = np.abs(np.diagonal(R1, axis1=1, axis2=2))
    singular = d.min(axis=1) < SINGULAR_TOL * d.max(axis=1)
    if singular.any():
        R1[singular] = np.eye(20)
    X = -np.linalg.solve(R1, np.swapaxes(Q1, 1, 2) @ M0)
    ev, V = np.linalg.eig(X)  # (N, 20), (N, 20, 20)
    real = np.abs(ev.imag) <= IMAG_TOL * (1.0 + np.abs(ev.real))
    real &= ~singular[:, None]
    inst, k = np.nonzero(real)
    vec = V[inst, :, k]  # (C, 20)
    j = np.argmax(np.abs(vec[:, _CUBE]), axis=1)
    y = np.take_along_axis(vec, _RATIO[j], axis=1)
    y = y / np.take_along_axis(y, np.argmax(np.abs(y), axis=1)[:, None], axis=1)
    y = y.real
    o = np.empty((len(inst), N_TX))
    with np.errstate(divide="ignore", invalid="ignore"):
        o[:, 0] = ev[inst, k].real / alpha[inst]
        o[:, 1:] = -np.einsum("ci,cik->ck", y, a[inst]) / np.einsum("ci,cik->ck", y, b[inst])
    return inst, o


def _sv_ratio(M):
    sv = np.linalg.svd(M, compute_uv=False)
    return sv[:, -1] / np.maximum(sv[:, 0], 1e-300)


def _singular(M0, M1):
    """Instances (N,) whose pencil M0 + t' M1 is singular (rank-deficient at every t').

    A generic instance gives a smallest relative singular value ~1e-8..1e-4 at a fixed t',
    a coplanar one ~1e-17 at every t'; a second t' confirms (and excludes a true root).
    """
    sing = _sv_ratio(M0 + 0.37 * M1) < SINGULAR_TOL
    idx = np.nonzero(sing)[0]
    if len(idx):
        sing[idx] = _sv_ratio(M0[idx] - 1.3 * M1[idx]) < SINGULAR_TOL
    return sing


def _rank_residual(A, B, c, o):
    F = A + B * o[:, None, 1:] + c[:, :, None] * o[:, None, :1]
    sv = np.linalg.svd(F, compute_uv=False)
    return np.sqrt(sv[:, 3] ** 2 + sv[:, 4] ** 2) / np.maximum(sv[:, 0], 1e-300)


def _polish(A, B, c, o, iters: int = NEWTON_STEPS):
    """Newton on E(o, U) = Ft[3:] - U Ft[:3] (14 x 14, real) from the candidates o (C, 8)."""
    return newton_bilinear(A, B, c, o, 3, iters)[0]


def _solve_normalised(A, B, c):
    """Accepted solutions (normalised) and their instance indices, best first per instance."""
    inst, o = _candidates(A, B, c)
    fin = np.isfinite(o).all(axis=1)
    inst, o = inst[fin], o[fin]
    if len(inst) == 0:
        return inst, o
    Ai, Bi, ci = A[inst], B[inst], c[inst]
    x, res = _newton(Ai, Bi, ci, o, NEWTON_STEPS)
    keep = np.isfinite(x).all(axis=1) & (res <= RANK_TOL)
    keep &= np.abs(x).max(axis=1) <= MAX_OFFSET
    inst, x, res = inst[keep], x[keep], res[keep]
    order = np.lexsort((res, inst))
    return inst[order], x[order]


def _newton(A, B, c, o, iters):
    """Polished candidates (C, 8) and their rank residuals (C,)."""
    try:
        x = _polish(A, B, c, o, iters)
    except np.linalg.LinAlgError:  # a singular Jacobian: polish one by one
        x = np.array([_polish_one(A[i], B[i], c[i], o[i], iters) for i in range(len(o))])
    x = np.where(np.isfinite(x), x, o)
    return x, _rank_residual(A, B, c, np.where(np.isfinite(x), x, 0.0))


def _polish_one(A, B, c, o, iters):
    try:
        return _polish(A[None], B[None], c[None], o[None], iters)[0]
    except np.linalg.LinAlgError:
        return o


_LATER = np.triu(np.ones((20, 20), bool), 1)


def _unique(w: np.ndarray) -> np.ndarray:
    """Indices of the rows of w (k, 8), best first, that do not repeat an earlier row."""
    k = len(w)
    if k <= 1:
        return np.arange(k)
    tol = DEDUP_TOL * (1.0 + np.abs(w).max(axis=1))
    near = np.abs(w[:, None] - w[None]).max(axis=2) <= tol[None, :]
    return np.nonzero(~(near & _LATER[:k, :k]).any(axis=0))[0]


def solve_offsets_6r8s_batch(Z: np.ndarray) -> list[list[np.ndarray]]:
    """:func:`solve_offsets_6r8s` for a stack of instances.

    Parameters
    ----------
    Z : ndarray, shape (N, 6, 8)
        Complete TDOA matrices, metres.

    Returns
    -------
    list (length N) of lists of ndarray, shape (8,)
        The real offset solutions of every instance, metres (an empty list for an instance
        whose matrix is numerically degenerate).

    Raises
    ------
    InputError
        Wrong shape or non-finite entries.
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 3 or Z.shape[1:] != (M_RX, N_TX):
        raise InputError(f"Z must have shape (N, 6, 8) (6 receivers x 8 senders), got {Z.shape}")
    Z = check_matrix(Z, "solve_offsets_6r8s", ndim=3)
    Nb = Z.shape[0]
    out: list[list[np.ndarray]] = [[] for _ in range(Nb)]
    if Nb == 0:
        return out
    # z_ij - mu_j = ||r_i - s_j|| + (o_j - mu_j): a per-sender shift is exact, and it keeps
    # the normalised offsets at the scale of the geometry however large the true ones are
    Zn, mu, s = centre_columns(Z)
    # every column constant to rounding: nothing to solve
    spread = s * np.abs(Zn).max(axis=(1, 2))
    idx = np.nonzero(spread > 1e-12 * (1.0 + np.abs(mu).max(axis=1)))[0]
    if len(idx) == 0:
        return out
    Zn = Zn[idx]
    A, B, c = _coefficients(Zn)
    with np.errstate(all="ignore"):
        try:
            inst, x = _solve_normalised(A, B, c)
        except np.linalg.LinAlgError:  # a singular instance somewhere in the stack
            if len(idx) == 1:
                return out
            return [solve_offsets_6r8s_batch(Z[b : b + 1])[0] for b in range(Nb)]
    if len(inst) == 0:
        return out
    w = x * s[idx[inst], None] + mu[idx[inst]]  # metres
    bounds = np.searchsorted(inst, np.arange(len(idx) + 1)).tolist()
    for i, b in enumerate(idx.tolist()):
        lo, hi = bounds[i], bounds[i + 1]
        if hi > lo:
            out[b] = list(w[lo:hi][_unique(x[lo:hi])])
    return out


def solve_offsets_6r8s(Z: np.ndarray) -> list[np.ndarray]:
    """All real sender offsets of a minimal 3-D TDOA matrix with 6 receivers and 8 senders.

    Hidden-variable eigenvalue solver (20 x 20) for the rank-3 condition of the doubly
    compacted matrix, with Newton polishing; see the module docstring for the derivation.

    Parameters
    ----------
    Z : ndarray, shape (6, 8)
        ``z_ij = ||r_i - s_j|| + o_j`` in metres, rows = receivers, complete.

    Returns
    -------
    list of ndarray, shape (8,)
        Every real solution (at most 14), metres; the true offsets are among them.

    Raises
    ------
    InputError
        Wrong shape, NaN or inf.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s, o = rng.normal(size=(6, 3)), rng.normal(size=(8, 3)), 10 * rng.normal(size=8)
    >>> Z = np.linalg.norm(r[:, None] - s[None], axis=2) + o
    >>> sols = solve_offsets_6r8s(Z)
    >>> 1 <= len(sols) <= 14, min(float(np.abs(x - o).max()) for x in sols) < 1e-8
    (True, True)
    """
    Z = np.asarray(Z, dtype=float)
    if Z.shape != (M_RX, N_TX):
        raise InputError(f"Z must have shape (6, 8) (6 receivers x 8 senders), got {Z.shape}")
    sols = solve_offsets_6r8s_batch(Z[None])[0]
    if not sols:
        _check_degenerate(Z)
    return sols


def _check_degenerate(Z: np.ndarray) -> None:
    """Raise DegenerateError when the 6 x 8 problem is not minimal (checked after a failure)."""
    Zn, mu, s = centre_columns(Z[None])
    if not s[0] * np.abs(Zn).max() > 1e-12 * (1.0 + np.abs(mu).max()):
        raise DegenerateError(
            "every column of Z is constant: each sender is equally far from all receivers"
        )
    with np.errstate(all="ignore"):
        M0, M1, *_ = _pencil(*_coefficients(Zn))
    if _singular(M0, M1)[0]:
        raise DegenerateError(
            "the rank-3 pencil of the 6r/8s problem is singular: the receivers or the senders "
            "are (nearly) coplanar, so the offsets are not determined by the rank condition; "
            "use solvers.tdoa.solve_tdoa_planar for receivers in a plane"
        )
