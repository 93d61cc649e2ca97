"""TOA calibration with receivers and senders in the same dimension, by factorization.

The two-step scheme of Kuang, Burgess, Torstensson and Åström (ICASSP 2013) as used by the
stratified TDOA method (Kuang and Åström; also the by-product case of the
dimension-difference paper). Derivation (checked in ``tests/test_toa_factorization.py``):

With the gauge ``r_1 = 0`` the doubly compacted matrix

    D~[i, j] = d[i,j]^2 - d[1,j]^2 - d[i,1]^2 + d[1,1]^2 = -2 r_i^T (s_j - s_1)

(``i, j >= 2``) has rank ``K``. A compact SVD gives ``D~ = -2 X Y`` with ``X`` (m-1, K) and
``Y`` (K, n-1), so that ``r_i = B x_i`` and ``s_j - s_1 = B^-T y_j`` for an unknown
invertible ``B`` (K, K). Writing ``H = B^T B`` and ``beta = B^T s_1``:

* receiver equations (i >= 2, linear):  ``d[i,1]^2 - d[1,1]^2 = x_i^T H x_i - 2 x_i^T beta``
* sender equations (j >= 1, rational): ``d[1,j]^2 = (beta + y_j)^T H^-1 (beta + y_j)``
  with ``y_1 = 0``.

There are ``N = K + K(K+1)/2`` unknowns (9 in 3D, 5 in 2D). With ``m - 1 >= N`` the receiver
equations alone fix ``(H, beta)`` linearly (10r/4s in 3D, 6r/3s in 2D). With ``m - 1 = N - 1``
a one-parameter family ``theta0 + t theta1`` remains; clearing ``det H`` the sender equations
become polynomials of degree ``K + 1`` in ``t``, and the least-squares stationary points over
all of them are the eigenvalues of a companion matrix (9r/5s in 3D, 5r/5s in 2D after the
TDOA offsets). The Euclidean upgrade is ``B = chol(H)^T`` (a rotation of the solution is
the remaining gauge). Receivers and senders exchange roles by transposing ``D``.
"""

from __future__ import annotations

import numpy as np

from .._input import check_dim, check_matrix
from .._linalg import thin_svd
from ..errors import DegenerateError, InputError
from ..geometry import Geometry

__all__ = ["n_unknowns", "solve_factorization", "upgrade"]

#: Relative size of the K-th singular value of the compacted matrix below which it is rank
#: deficient.
RANK_TOL = 1e-9
#: Reciprocal condition number below which a linear system counts as rank deficient.
COND_TOL = 1e-11


def n_unknowns(dim: int) -> int:
    """Number of unknowns ``K + K(K+1)/2`` of the upgrade (9 in 3D, 5 in 2D)."""
    return dim + dim * (dim + 1) // 2


def _design(X: np.ndarray) -> np.ndarray:
    """Rows ``[x_a x_b (a <= b, doubled off the diagonal), -2 x]`` for the receiver system."""
    K = X.shape[1]
    ia, ib = np.triu_indices(K)
    quad = X[:, ia] * X[:, ib] * np.where(ia == ib, 1.0, 2.0)
    return np.hstack([quad, -2.0 * X])


def _unpack(theta: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    nq = K * (K + 1) // 2
    ia, ib = np.triu_indices(K)
    H = np.zeros((*theta.shape[:-1], K, K))
    H[..., ia, ib] = theta[..., :nq]
    H[..., ib, ia] = theta[..., :nq]
    return H, theta[..., nq:]


def _compact(D: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rank-K factorization ``D~ = -2 X Y`` and the singular values of ``D~``."""
    D2 = D * D
    Dt = D2[1:, 1:] - D2[:1, 1:] - D2[1:, :1] + D2[0, 0]
    U, sv, Vt = thin_svd(Dt)
    X = U[:, :K]
    Y = -0.5 * sv[:K, None] * Vt[:K]
    return X, Y, sv


def upgrade(
    X: np.ndarray, Y: np.ndarray, H: np.ndarray, beta: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Euclidean upgrade: positions from the factorization and ``(H, beta)``.

    Parameters
    ----------
    X : ndarray, shape (m-1, K)
        Receiver factor (``r_i = B x_i`` for receivers 2..m).
    Y : ndarray, shape (K, n-1)
        Sender factor (``s_j - s_1 = B^-T y_j`` for senders 2..n).
    H : ndarray, shape (K, K)
        ``B^T B``; must be positive definite for a real solution.
    beta : ndarray, shape (K,)
        ``B^T s_1``.

    Returns
    -------
    (receivers (m, K), senders (n, K)) in metres with ``r_1 = 0``, or None when ``H`` is not
    positive definite (the solution is complex).
    """
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return None
    B = L.T  # H = B^T B
    K = H.shape[0]
    r = np.vstack([np.zeros((1, K)), X @ B.T])
    s1 = np.linalg.solve(B.T, beta)
    s = np.vstack([s1[None], s1[None] + np.linalg.solve(B.T, Y).T])
    return r, s


def _poly_coeffs(
    theta0: np.ndarray, theta1: np.ndarray, Y: np.ndarray, d1: np.ndarray, K: int
) -> np.ndarray:
    """Coefficients (n, K+2) (ascending) of ``f_j(t) = v^T adj(H) v - d1j^2 det H``.

    ``f_j`` is a polynomial of degree K + 1 in t; it is recovered exactly by interpolation
    at K + 2 points.
    """
    npts = K + 2
    scale = max(float(np.linalg.norm(theta0)), 1e-6)
    ts = scale * np.cos(np.pi * (np.arange(npts) + 0.5) / npts)
    H, beta = _unpack(theta0[None] + ts[:, None] * theta1[None], K)  # (P, K, K), (P, K)
    V = beta[:, :, None] + np.hstack([np.zeros((K, 1)), Y])[None]  # (P, K, n)
    det = np.linalg.det(H)
    adj = _adjugate(H)
    vals = np.einsum("pkj,pkl,plj->pj", V, adj, V) - d1[None] ** 2 * det[:, None]
    Vand = np.vander(ts / scale, npts, increasing=True)
    c = np.linalg.solve(Vand, vals)  # coefficients in t/scale
    return (c / scale ** np.arange(npts)[:, None]).T


def _adjugate(H: np.ndarray) -> np.ndarray:
    """Adjugate of a stack of small square matrices (cofactor formula, no inversion)."""
    K = H.shape[-1]
    if K == 1:
        return np.ones_like(H)
    adj = np.empty_like(H)
    idx = np.arange(K)
    for a in range(K):
        for b in range(K):
            minor = H[..., idx != b, :][..., :, idx != a]
            adj[..., a, b] = (-1) ** (a + b) * np.linalg.det(minor)
    return adj


def _solve_receiver_side(
    D: np.ndarray, K: int, rounds: int = 10
) -> tuple[list[tuple[np.ndarray, np.ndarray]], float]:
    """Solutions with the receiver equations of ``D`` and the relative sender misfit."""
    m = D.shape[0]
    N = n_unknowns(K)
    X, Y, sv = _compact(D, K)
    if sv[0] <= 0 or sv[K - 1] <= RANK_TOL * sv[0]:
        rank = int(np.sum(sv > RANK_TOL * sv[0])) if sv[0] > 0 else 0
        plane = {1: "coincide", 2: "are collinear", 3: "are coplanar"}.get(K, "are degenerate")
        raise DegenerateError(
            f"the compacted TOA matrix has rank {rank} < {K}: the receivers or the senders "
            f"{plane} (they do not span {K}-D); if the receivers lie in a lower-dimensional "
            f"subspace use solvers.toa.solve_lower_dim with p={K - 1}"
        )
    M = _design(X)
    D2 = D * D
    rhs = D2[1:, 0] - D2[0, 0]
    # a full V (N x N) is needed below only when M is wide; with the roles exchanged
    # m - 1 is the number of senders, so U stays economy (a full U is (m - 1)^2)
    Um, sm, Vtm = np.linalg.svd(M, full_matrices=True) if m - 1 < N else thin_svd(M)
    if m - 1 >= N:
        if sm[-1] <= COND_TOL * sm[0]:
            raise DegenerateError(
                "the receiver equations of the TOA upgrade are rank deficient: the receivers "
                "lie on a common quadric; move one receiver or add receivers"
            )
        theta = Vtm.T @ ((Um[:, :N].T @ rhs) / sm)
        H, beta = _unpack(theta, K)
        out = upgrade(X, Y, H, beta)
        return ([] if out is None else [out]), 0.0
    if m - 1 != N - 1:
        return _solve_family(X, Y, M, rhs, D[0], K, rounds=rounds)
    if sm[-1] <= COND_TOL * sm[0]:
        raise DegenerateError(
            "the receiver equations of the TOA upgrade are rank deficient: the receivers lie "
            "on a common quadric; move one receiver or add receivers"
        )
    theta0 = Vtm[: N - 1].T @ ((Um.T @ rhs) / sm)
    theta1 = Vtm[N - 1]
    C = _poly_coeffs(theta0, theta1, Y, D[0], K)  # (n, K+2)
    # least squares over all sender equations: stationary points of sum_j f_j(t)^2 / w_j
    w = np.maximum(np.abs(C).max(axis=1), np.finfo(float).tiny)
    Cn = C / w[:, None]
    g = np.zeros(2 * K + 3)
    for c in Cn:
        g += np.convolve(c, c)
    dg = np.polynomial.polynomial.polyder(g)
    roots = np.polynomial.polynomial.polyroots(dg)  # companion-matrix eigenvalues
    cand = np.unique(roots.real[np.abs(roots.imag) <= 1e-6 * np.maximum(1, np.abs(roots))])
    sols = []
    for t in cand:
        H, beta = _unpack(theta0 + t * theta1, K)
        out = upgrade(X, Y, H, beta)
        if out is None:
            continue
        cost = float(np.polynomial.polynomial.polyval(t, g))
        sols.append((cost, out))
    sols.sort(key=lambda c: c[0])
    return [s for _, s in sols[:1]], 0.0


def _sender_eqs(theta: np.ndarray, Y: np.ndarray, d1: np.ndarray, K: int) -> np.ndarray:
    """Relative residuals of the sender equations for a stack of theta (S, N) -> (S, n)."""
    H, beta = _unpack(theta, K)
    V = beta[:, :, None] + np.hstack([np.zeros((K, 1)), Y])[None]  # (S, K, n)
    try:
        W = np.linalg.solve(H, V)
    except np.linalg.LinAlgError:
        return np.full((theta.shape[0], V.shape[2]), np.inf)
    return np.einsum("skj,skj->sj", V, W) / np.maximum(d1**2, 1e-300) - 1.0


def _solve_family(X, Y, M, rhs, d1, K, starts: int = 48, iters: int = 80, rounds: int = 10):
    """Fewer receiver equations than unknowns: Levenberg–Marquardt over the affine family.

    The receiver equations leave ``theta = theta0 + T t`` with ``k = N - (m - 1)``
    parameters; the ``n`` sender equations (more than ``k``) are solved in the
    least-squares sense from ``starts`` random starts (up to ``rounds`` batches of them,
    until one fits exactly), keeping positive-definite ``H``.
    """
    Um, sm, Vtm = np.linalg.svd(M, full_matrices=True)
    r = len(sm)
    if sm[-1] <= COND_TOL * sm[0]:
        raise DegenerateError(
            "the receiver equations of the TOA upgrade are rank deficient: the receivers lie "
            "on a common quadric; move one receiver or add receivers"
        )
    theta0 = Vtm[:r].T @ ((Um.T @ rhs) / sm)
    T = Vtm[r:].T  # (N, k)
    k = T.shape[1]
    rng = np.random.default_rng(0)
    scale = max(float(np.linalg.norm(theta0)), 1e-6)

    def f(tt):
        v = _sender_eqs(theta0[None] + tt @ T.T, Y, d1, K)
        return np.where(np.isfinite(v), v, 1e6)

    def lm(t):
        S = t.shape[0]
        lam = np.full(S, 1e-3)
        cur = f(t)
        cost = (cur**2).sum(axis=1)
        eps = 1e-7 * scale
        for _ in range(iters):
            J = np.stack([(f(t + eps * np.eye(k)[a]) - cur) / eps for a in range(k)], axis=2)
            JTJ = np.einsum("sja,sjb->sab", J, J)
            g = np.einsum("sja,sj->sa", J, cur)
            damp = lam[:, None, None] * np.eye(k) * (1 + np.einsum("saa->sa", JTJ)[:, :, None])
            step = -np.linalg.solve(JTJ + damp, g[..., None])[..., 0]
            tn = t + step
            new = f(tn)
            cn = (new**2).sum(axis=1)
            better = cn < cost
            t[better], cur[better], cost[better] = tn[better], new[better], cn[better]
            lam = np.where(better, lam / 3, lam * 4)
            if cost.min() < 1e-26:
                break
        return t, cost

    ts, costs = [], []
    for rnd in range(rounds):
        t = scale * rng.normal(size=(starts, k)) * (0.3 + rnd)
        if rnd == 0:
            t[0] = 0.0
        t, cost = lm(t)
        ts.append(t)
        costs.append(cost)
        if cost.min() < 1e-20:  # an exact fit: no need for more starts
            break
    t, cost = np.vstack(ts), np.concatenate(costs)
    out = []
    for b in np.argsort(cost):
        H, beta = _unpack(theta0 + T @ t[b], K)
        sol = upgrade(X, Y, H, beta)
        if sol is not None:
            out.append(sol)
            break
    return out, (float(cost.min()) if out else np.inf)


def solve_factorization(D: np.ndarray, dim: int = 3, *, search_rounds: int = 10) -> list[Geometry]:
    """TOA self-calibration, receivers and senders both in ``dim`` dimensions.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Distances ``||r_i - s_j||`` in metres, rows = receivers, complete (no NaN),
        ``|d_ij| <= 1e12``.
    dim : int
        Dimension ``K`` of both point sets (3: space, 2: plane).
    search_rounds : int
        Batches of 48 random starts of the local search of the small cases (7r/6s, 6r/8s),
        tried until one fits exactly: 10 finds the solution of exact data in 99.75 % /
        100 % of random 7r/6s / 6r/8s instances; RANSAC, which tries many sub-blocks, uses
        fewer (faster; a miss only loses one hypothesis).

    Solvable sizes: ``m >= K + K(K+1)/2 + 1`` receivers and ``n >= K + 1`` senders (linear,
    10r/4s in 3D, 6r/3s in 2D), the same with the roles exchanged, or one fewer receiver
    (9r/5s in 3D, 5r/5s in 2D; one unknown solved by a companion matrix over the sender
    equations). More data gives the linear least-squares solution. Smaller problems with
    enough equations overall (7r/6s, 6r/8s in 3D) use the receiver equations and solve
    the remaining few parameters from the sender equations by Levenberg–Marquardt from
    several starts (the TOA problem is overdetermined there; a local method, so not
    guaranteed to find the solution).

    Returns
    -------
    list of Geometry
        All real solutions found (zero or one here): receivers (m, K) with the first at the
        origin, senders (n, K). Empty when the upgrade has no real solution (``H`` not
        positive definite).

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, an entry beyond 1e12 m, too few receivers and senders.
    DegenerateError
        Receivers or senders do not span ``dim`` dimensions, or the upgrade system is rank
        deficient.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> r, s = rng.normal(size=(10, 3)), rng.normal(size=(4, 3))
    >>> D = np.linalg.norm(r[:, None] - s[None], axis=2)
    >>> [g] = solve_factorization(D, 3)
    >>> bool(np.allclose(g.distances(), D))
    True
    """
    K = check_dim(dim)
    D = check_matrix(D, "solve_factorization", name="D", calibrate="solvers.toa.calibrate")
    m, n = D.shape
    N = n_unknowns(K)
    if m < K + 1 or n < K + 1:
        raise InputError(
            f"too few receivers or senders for TOA in {K}-D: need at least {K + 1} of each, "
            f"got D of shape {m} x {n}"
        )
    if m - 1 >= N:
        flip = False
    elif n - 1 >= N:
        flip = True
    elif m - 1 == N - 1 and n >= K + 2:
        flip = False
    elif n - 1 == N - 1 and m >= K + 2:
        flip = True
    elif (m - 1) + n >= N + 1 and m >= K + 2 and n >= K + 2:
        # neither side alone: receiver equations + nonlinear least squares on the rest
        flip = n > m
    else:
        raise InputError(
            f"too few receivers and senders for the factorization TOA solver in {K}-D: need "
            f"{N + 1} receivers (or senders), or {N} with at least {K + 2} of the other, or "
            f"at least {K + 2} of each with (m - 1) + n > {N}; got D of shape {m} x {n}"
        )
    family = m - 1 < N - 1 and n - 1 < N - 1
    sols, cost = _solve_receiver_side(D.T if flip else D, K, search_rounds)
    if family and cost > 1e-20:
        # the local search may have missed: try the other orientation, keep the better fit
        other, cost2 = _solve_receiver_side(D if flip else D.T, K, search_rounds)
        if other and cost2 < cost:
            sols, flip = other, not flip
    out = []
    for a, b in sols:
        r, s = (b, a) if flip else (a, b)
        g = Geometry(
            receivers=r,
            senders=s,
            metadata={"solver": "toa.factorization", "roles_exchanged": flip},
        )
        g.residuals = D - g.distances()
        out.append(g)
    return out
