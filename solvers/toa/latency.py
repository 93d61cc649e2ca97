"""TOA with one unknown latency: ``D_ij = ||r_i - s_j|| + l`` (issue 14, item 3).

A sound card without a loopback channel adds one delay between its output and its input
to every time of flight; times the speed of sound it is a length ``l`` common to every
entry. It is one more parameter of the TOA model, estimated inside the one robust
estimator: :class:`LatencyToaModel` is the TOA model whose hypotheses carry ``l``
(``Hypothesis.u = [0, l]``, the device-offset slot), whose nodes are placed on
``D - l`` and whose every refinement is the joint bundle adjustment
(:func:`soundgeom.solvers.refine.schur.refine_nodes` with ``latency=``).

Initialisation (:func:`latency_start`): a 1-D search over ``l``. For each trial value the
complete block of ``D - l`` is solved by the linear minimal-problem solver of the model
(factorization in the full-dimensional case, the dimension-difference solver for receivers
in a subspace, both overdetermined least squares) and scored by the RMS of its residual;
the best grid point is refined by golden-section search. The alternative, the TDOA chain
(``calibrate(D, "tdoa")``, the latency as the median of the senders' offsets), was measured
against it on five random 10 x 8 scenes in 3-D, 2 mm noise, latency 0.1-1.5 m: start
error median 9.0 mm (max 28 mm) for the search in 0.37 s, 5.4 mm (max 9.6 mm) for the TDOA
chain in 2.6 s. Both are well inside the bundle adjustment's basin; the search was chosen
because it is 7 times faster and needs only the TOA model's minimal block plus one spare
row or column (the TDOA chain needs 9 x 5 complete in 3-D, more than a table's 7 x 4).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import DegenerateError, InputError
from ..robust import Hypothesis
from .calibrate import ToaModel
from .factorization import solve_factorization
from .lower_dim import solve_lower_dim

__all__ = ["DelayToaModel", "LatencyToaModel", "latency_start"]

#: Grid points of the 1-D search and golden-section iterations after it.
GRID = 161
GOLDEN_ITERS = 60


def _complete_block(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of a large complete block (greedy: drop the emptiest line)."""
    rows = np.ones(D.shape[0], bool)
    cols = np.ones(D.shape[1], bool)
    obs = np.isfinite(D)
    while True:
        sub = obs[np.ix_(rows, cols)]
        if sub.all():
            return np.flatnonzero(rows), np.flatnonzero(cols)
        mr = (~sub).sum(axis=1) / max(cols.sum(), 1)
        mc = (~sub).sum(axis=0) / max(rows.sum(), 1)
        if mr.max() >= mc.max():
            rows[np.flatnonzero(rows)[np.argmax(mr)]] = False
        else:
            cols[np.flatnonzero(cols)[np.argmax(mc)]] = False


def _score(B: np.ndarray, K: int, p: int | None) -> float:
    """RMS residual of the linear TOA solution of the complete block ``B`` (inf: none)."""
    if (B <= 0).any():
        return math.inf
    try:
        if p is not None:
            sols = solve_lower_dim(B, p, clamp_heights=True)
        else:
            sols = solve_factorization(B, K)
    except (DegenerateError, InputError, np.linalg.LinAlgError):
        return math.inf
    if not sols:
        return math.inf
    r = B - sols[0].distances()
    return float(np.sqrt(np.mean(r**2)))


def latency_start(D: np.ndarray, *, dim: int = 3, receiver_dim: int | None = None) -> float:
    """Starting value of the common latency (metres) by a 1-D search.

    Parameters
    ----------
    D : ndarray, shape (m, n)
        Distances plus the latency, metres (NaN missing).
    dim, receiver_dim : int
        As in :func:`soundgeom.solvers.toa.calibrate`.

    Returns
    -------
    float
        The latency minimizing the residual of the linear solution of the largest complete
        block, metres, searched in ``(-max D, min D)``.

    Raises
    ------
    InputError
        No complete block with a spare row or column beyond the minimal problem.
    """
    rows, cols = _complete_block(D)
    B = D[np.ix_(rows, cols)]
    p = receiver_dim if receiver_dim is not None and receiver_dim < dim else None
    # the linear solvers need a spare row or column for the residual to say anything
    if p is not None:
        from .lower_dim import min_receivers

        need = (min_receivers(p) + 1, p + 1), (min_receivers(p), p + 2)
    else:
        from .factorization import n_unknowns

        N = n_unknowns(dim)
        need = (N + 2, dim + 1), (N + 1, dim + 2), (dim + 2, N + 1), (dim + 1, N + 2)
    if not any(B.shape[0] >= a and B.shape[1] >= b for a, b in need):
        raise InputError(
            f"too few nodes to estimate a latency: the largest complete block is {B.shape[0]} "
            f"x {B.shape[1]}; the latency needs one more receiver or sender than the minimal "
            f"TOA problem ({' or '.join(f'{a} x {b}' for a, b in need)})"
        )
    if p is None and B.shape[0] < B.shape[1]:
        B = B.T  # the factorization takes either role
    lo, hi = -float(B.max()), float(B.min())
    grid = np.linspace(lo, hi, GRID)[:-1]
    sc = np.array([_score(B - t, dim, p) for t in grid])
    if not np.isfinite(sc).any():
        raise DegenerateError("no trial latency gives a real TOA solution")
    k = int(np.argmin(sc))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = _score(B - c, dim, p), _score(B - d, dim, p)
    for _ in range(GOLDEN_ITERS):
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = _score(B - c, dim, p)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = _score(B - d, dim, p)
    best = min((fc, c), (fd, d), (sc[k], grid[k]))
    return float(best[1])


class LatencyToaModel(ToaModel):
    """``D_ij = ||r_i - s_j|| + l_g(i)``: unknown latencies (metres), each shared by a group
    of receivers.

    The layout is the plug-in: one latency common to every receiver (this class, a sound
    card's output-to-input latency; ``Hypothesis.u = [0, l]``) or one per receiver
    (:class:`DelayToaModel`, ``per_receiver = True``: ``u = [0, d_1, ..., d_m]``). Either
    way each latency is the clock offset of a "device" holding its receivers (the
    device-offset slot of the hypothesis, the device layout of the bundle adjustment and
    of the joint information), started at ``l0``.
    """

    name = "toa-latency"
    #: One latency per receiver (else one shared by every receiver).
    per_receiver = False

    def __init__(self, D: np.ndarray, dim: int, receiver_dim: int | None, l0: float) -> None:
        self.l0 = float(l0)
        super().__init__(D, dim, receiver_dim)
        #: Latency of each receiver (index into ``u[1:]``), (m,) int.
        self.group = np.arange(self.m) if self.per_receiver else np.zeros(self.m, dtype=int)
        self.n_latencies = self.m if self.per_receiver else 1

    def _u0(self) -> np.ndarray:
        return np.r_[0.0, np.full(self.n_latencies, self.l0)]

    def _lat(self, h: Hypothesis) -> np.ndarray:
        """Latency of each receiver under ``h``, (m, 1) metres."""
        return h.u[1:][self.group][:, None]

    def prepare(self, M: np.ndarray) -> np.ndarray:
        """The raw matrix is kept; the solvers see ``D - l0``."""
        self.raw = M
        return M - self.l0

    def measured(self, h: Hypothesis) -> np.ndarray:
        """``D - l`` under the hypothesis' latencies."""
        return self.raw - self._lat(h)

    def residuals(self, h: Hypothesis, M: np.ndarray | None = None) -> np.ndarray:
        """Measured minus modelled, metres (``M``: prepared, as ``self.M``)."""
        raw = self.raw if M is None else M + self.l0
        return raw - self._lat(h) - np.linalg.norm(h.R[:, None] - h.S[None], axis=2)

    def refine(self, h, mask, loss, f_scale, max_iter=100) -> Hypothesis:
        """Joint robust bundle adjustment of the nodes and the latencies."""
        from ..refine.schur import refine_nodes

        lat = h.u[1:] if self.per_receiver else float(h.u[1])  # refine_nodes' two layouts
        fit = refine_nodes(self.raw, h.R, h.S, None, mask, receiver_dim=self.p, loss=loss,
                           f_scale=f_scale, max_iter=max_iter, latency=lat)  # fmt: skip
        return Hypothesis(fit.receivers, fit.senders, None, h.problem, np.r_[0.0, fit.latency])

    def sender_subset(self, cols: np.ndarray) -> LatencyToaModel:
        """The model on the senders ``cols`` (the raw matrix sliced too)."""
        sub = super().sender_subset(cols)
        sub.raw = self.raw[:, cols]
        return sub

    def solve(self, problem, rows, cols) -> list[Hypothesis]:
        """The TOA minimal problems on ``D - l0``."""
        out = super().solve(problem, rows, cols)
        for h in out:
            h.u = self._u0()
        return out

    def empty(self, problem: str = "") -> Hypothesis:
        """Nothing placed; the starting latencies."""
        h = super().empty(problem)
        h.u = self._u0()
        return h

    @property
    def receiver_unknowns(self) -> int:
        """Position of one receiver (and its own latency)."""
        return super().receiver_unknowns + int(self.per_receiver)

    def free_parameters(self, h: Hypothesis) -> int:
        """Node parameters plus the latencies."""
        return super().free_parameters(h) + self.n_latencies

    def covariances(self, h: Hypothesis, inliers: np.ndarray, noise: float):
        """Node covariances with the latencies as nuisance parameters (joint information):
        latency ``k`` is the clock offset of device ``k + 1`` holding its receivers."""
        from ..robust.scoring import node_covariances

        rc, sc, _, dc = node_covariances(
            h.R, h.S, np.zeros(self.n), inliers, noise, self.p, devices=1 + self.group,
            n_devices=1 + self.n_latencies, device_offsets=h.u, fixed_offsets=True,
        )  # fmt: skip
        # 1-sigma of every latency (NaN: none of its receivers in the information)
        self._lat_std = (
            np.full(self.n_latencies, np.nan)
            if dc is None
            else np.sqrt(np.maximum(np.diag(dc), 0.0))
        )
        return rc, sc, None

    def extra_fields(self, h: Hypothesis, inliers: np.ndarray, noise: float) -> dict:
        """The latencies (metres) and their 1-sigma."""
        sd = getattr(self, "_lat_std", np.full(self.n_latencies, np.nan))
        if self.per_receiver:
            return {"receiver_delays_m": h.u[1:].copy(), "receiver_delays_std_m": sd}
        return {"latency_m": float(h.u[1]), "latency_std_m": float(sd[0])}


class DelayToaModel(LatencyToaModel):
    """``D_ij = ||r_i - s_j|| + d_i``: one unknown delay per receiver (metres).

    A channel's own latency (or its acoustic centre) on top of the card's: the latency
    model with every receiver in a group of its own (``Hypothesis.u = [0, d_1, ..., d_m]``),
    started from the common latency ``l0`` of :func:`latency_start` for every receiver.
    Determined when the senders surround the receivers (otherwise a delay trades against
    a move of its receiver towards them).
    """

    name = "toa-delays"
    per_receiver = True
