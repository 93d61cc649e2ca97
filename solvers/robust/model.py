"""What a measurement model supplies to the robust estimator.

A model is a :class:`NodeModel` subclass: it lists the minimal problems it can solve
(:meth:`NodeModel.problems`), solves one complete sub-block (:meth:`NodeModel.solve`,
returning no hypothesis rather than raising when the block is degenerate) and inherits the
shared node machinery of the receiver–sender models: residuals, robust placement of nodes
from the others (extension), refinement by the Schur-complement bundle adjustment of
:mod:`solvers.refine`, and parameter counts. The TOA model (no offsets) and the TDOA model
(one offset per sender) differ only in :attr:`NodeModel.tdoa` and their minimal problems; a
model with more parameters per node (devices with offsets and drift, issue 13) overrides
the residual, placement, refinement, parameter-count and covariance methods.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .._input import check_matrix
from .._noise import free_parameters
from ..refine.schur import refine_nodes

__all__ = ["Hypothesis", "MinimalProblem", "NodeModel"]

#: Entries beyond SCREEN_K times the matrix's 90th-percentile magnitude (after the model's
#: own normalisation, e.g. column centring for TDOA) cannot be distances in the same scene:
#: they are gross outliers from the start (placeholders such as 9999, overflowing timings)
#: and are kept out of every solver; they still get a residual and are never inliers.
SCREEN_K = 100.0


@dataclass(frozen=True)
class MinimalProblem:
    """A minimal problem of a model: the complete sub-block it needs and how to use it.

    Attributes
    ----------
    name : str
        Label, e.g. ``"9r/5s"`` or ``"6r/3s (receivers in 2-D)"`` (``Geometry.metadata``).
    rows, cols : int
        Receivers and senders of the complete block it needs.
    prior : float
        Relative frequency with which the estimator draws it among the available ones.
    sample_rows : int, optional
        Draw up to this many receivers when the block has more (an overdetermined solve).
    extend : dict
        Options of the extension of its hypotheses (:func:`solvers.tdoa._extend.locate`:
        ``samples``, ``rounds``, ``iters``).
    kind : str
        Model-specific tag telling :meth:`NodeModel.solve` which solver to call.
    """

    name: str
    rows: int
    cols: int
    prior: float = 1.0
    sample_rows: int | None = None
    extend: dict = field(default_factory=dict)
    kind: str = ""

    @property
    def size(self) -> int:
        """Measurements in one sample (for the adaptive stopping rule)."""
        return self.rows * self.cols


@dataclass
class Hypothesis:
    """A (possibly partial) geometry: NaN rows for nodes not placed yet.

    Attributes
    ----------
    R : ndarray, shape (m, d)
        Receivers, metres.
    S : ndarray, shape (n, d)
        Senders, metres.
    o : ndarray, shape (n,) or None
        Sender offsets (TDOA), metres.
    problem : str
        Name of the minimal problem it came from.
    u, e : ndarray, shape (K,) or None
        Device offsets (metres) and drifts of the asynchronous-device model.
    """

    R: np.ndarray
    S: np.ndarray
    o: np.ndarray | None = None
    problem: str = ""
    u: np.ndarray | None = None
    e: np.ndarray | None = None

    def copy(self) -> Hypothesis:
        """Deep copy."""
        o = None if self.o is None else self.o.copy()
        u = None if self.u is None else self.u.copy()
        e = None if self.e is None else self.e.copy()
        return Hypothesis(self.R.copy(), self.S.copy(), o, self.problem, u, e)

    @property
    def placed_receivers(self) -> np.ndarray:
        """Receivers with a finite position, (m,) bool."""
        return np.isfinite(self.R).all(axis=1)

    @property
    def placed_senders(self) -> np.ndarray:
        """Senders with a finite position (and offset), (n,) bool."""
        ok = np.isfinite(self.S).all(axis=1)
        return ok & np.isfinite(self.o) if self.o is not None else ok


class NodeModel:
    """Receiver–sender measurement model ``M_ij = ||r_i - s_j|| (+ o_j)`` (base class).

    Parameters
    ----------
    M : ndarray, shape (m, n)
        Measurements, metres, NaN where missing (already validated for shape and sign).
    dim : int
        Dimension of the senders.
    receiver_dim : int, optional
        ``dim - 1`` when the receivers lie in a hyperplane (kept there).

    Attributes
    ----------
    M : ndarray
        The measurements after :meth:`prepare` (e.g. TDOA columns centred).
    observed : ndarray of bool
        Finite entries.
    obs : ndarray of bool
        Entries the solvers may use (observed and not screened as absurd).
    screened : ndarray of bool
        Entries screened out before solving (:data:`SCREEN_K`).
    """

    #: Model name used in metadata (``"toa"``, ``"tdoa"``).
    name = "node"
    #: Senders carry an offset.
    tdoa = False

    def __init__(self, M: np.ndarray, dim: int, receiver_dim: int | None = None) -> None:
        # the one boundary check of every solver (values that could hang LAPACK, inf)
        M = check_matrix(M, f"{self.name}.calibrate", name="M", missing=True)
        self.K = int(dim)
        self.p = receiver_dim
        self.planar = receiver_dim is not None
        self.observed = np.isfinite(M)
        self.M = self.prepare(M)
        a = np.abs(self.M[self.observed])
        scale = float(np.percentile(a, 90)) if a.size else 0.0
        self.screened = self.observed & (
            np.abs(np.where(self.observed, self.M, 0.0)) > SCREEN_K * max(scale, 1e-300)
        )
        self.obs = self.observed & ~self.screened
        self.m, self.n = M.shape
        self.last_error = ""

    # ------------------------------------------------------------ model-specific
    def prepare(self, M: np.ndarray) -> np.ndarray:
        """Normalise the measurements before solving (identity; TDOA centres columns)."""
        return M

    def restore(self, h: Hypothesis) -> Hypothesis:
        """Undo :meth:`prepare` on a final hypothesis (identity)."""
        return h

    def problems(self) -> list[MinimalProblem]:
        """The minimal problems of this model for its shape, preferred first."""
        raise NotImplementedError

    def solve(
        self, problem: MinimalProblem, rows: np.ndarray, cols: np.ndarray
    ) -> list[Hypothesis]:
        """Partial hypotheses from the complete block ``rows x cols`` ([] when degenerate)."""
        raise NotImplementedError

    def too_few(self) -> str:
        """Message naming the smallest shapes this model needs."""
        return ", or ".join(f"{p.rows} receivers and {p.cols} senders" for p in self.problems())

    # ------------------------------------------------------------ node counts
    @property
    def sender_unknowns(self) -> int:
        """Parameters of one sender (position and offset)."""
        return self.K + (1 if self.tdoa else 0)

    @property
    def receiver_unknowns(self) -> int:
        """Parameters of one receiver."""
        return self.p if self.planar else self.K

    @property
    def weak_sender(self) -> int:
        """Inliers below which a sender is placed again (one more than its unknowns)."""
        return self.K + (1 if self.planar else 2) if self.tdoa else self.K + 1

    @property
    def weak_receiver(self) -> int:
        """Inliers below which a receiver is placed again."""
        return self.K + (2 if self.tdoa else 1)

    def free_parameters(self, h: Hypothesis) -> int:
        """Free parameters of a fit (:func:`solvers._noise.free_parameters`)."""
        return free_parameters(h.R, h.S, h.o, self.K, self.p)

    def measured(self, h: Hypothesis) -> np.ndarray:
        """The measurements in the form ``||r_i - s_j|| (+ o_j)`` under ``h`` (``self.M``;
        a device model removes its devices' offsets and drifts)."""
        return self.M

    def extra_fields(self, h: Hypothesis, inliers: np.ndarray, noise: float) -> dict:
        """Model-specific :class:`Geometry` fields of a final fit (none)."""
        return {}

    def sender_subset(self, cols: np.ndarray) -> NodeModel:
        """The same model on the senders ``cols`` only (a shallow copy with the sender
        columns sliced): the robust estimator samples and scores there when there are
        many senders. Models holding more per-sender state extend it."""
        sub = copy.copy(self)
        sub.M = self.M[:, cols]
        sub.observed = self.observed[:, cols]
        sub.obs = self.obs[:, cols]
        sub.screened = self.screened[:, cols]
        sub.n = len(cols)
        sub.last_error = ""
        return sub

    # ------------------------------------------------------------ shared machinery
    def residuals(self, h: Hypothesis, M: np.ndarray | None = None) -> np.ndarray:
        """Measured minus modelled, (m, n) metres (NaN where missing or not placed)."""
        M = self.M if M is None else M
        pred = np.linalg.norm(h.R[:, None] - h.S[None], axis=2)
        if h.o is not None:
            pred = pred + h.o[None]
        return M - pred

    def refine(
        self, h: Hypothesis, mask: np.ndarray, loss: str, f_scale: float, max_iter: int = 100
    ) -> Hypothesis:
        """Robust bundle adjustment of the placed nodes on ``mask`` (:func:`refine_nodes`)."""
        fit = refine_nodes(
            self.M,
            h.R,
            h.S,
            h.o,
            mask,
            receiver_dim=self.p,
            loss=loss,
            f_scale=f_scale,
            max_iter=max_iter,
        )
        return Hypothesis(fit.receivers, fit.senders, fit.offsets, h.problem)

    def _locate(
        self,
        P: np.ndarray,
        Mt: np.ndarray,
        mask: np.ndarray,
        thr: float,
        rng: np.random.Generator,
        fallback: bool,
        senders: bool,
        **kw,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Robust trilateration of targets (rows of ``Mt``) from anchors ``P``.

        With ``fallback``, targets with too few entries for the robust linear start (no
        spare entry to check them: e.g. a microphone heard by 4 speakers in 3-D) are placed
        by least squares on all their entries (the final classification judges them).
        """
        from ..tdoa._extend import locate  # (the tdoa package imports this module)

        geo = (
            {"tdoa": self.tdoa, "plane": self.planar}
            if senders
            else {"target_in_plane": self.planar}
        )
        X, used = locate(P, Mt, mask, threshold=thr, seed=rng, **geo, **kw)
        ok = np.isfinite(X).all(axis=1)
        lin = self.K - (1 if self.planar else 0) + (2 if senders and self.tdoa else 1)
        exact = ~ok & (mask.sum(axis=1) <= lin)
        if fallback and exact.any():  # too few entries to check them: fit them all
            X[exact], used[exact] = locate(
                P, Mt[exact], mask[exact], rounds=0, redundant=False, **geo
            )
        return X, used

    def place_senders(
        self,
        h: Hypothesis,
        which: np.ndarray,
        thr: float,
        rng: np.random.Generator,
        anchors: np.ndarray | None = None,
        fallback: bool = False,
        **kw,
    ) -> tuple[Hypothesis, np.ndarray, np.ndarray]:
        """Place the senders ``which`` from the placed receivers (``anchors``).

        Returns the hypothesis (senders that could not be placed keep their old value), the
        senders placed (bool, n) and the number of entries consistent with each (n,).
        ``fallback``: see :meth:`_locate`; ``kw`` go to :func:`solvers.tdoa._extend.locate`.
        """
        h = h.copy()
        vr = h.placed_receivers if anchors is None else anchors
        placed = np.zeros(self.n, dtype=bool)
        nused = np.zeros(self.n, dtype=int)
        if not which.any() or not vr.any():
            return h, placed, nused
        Mt, mask = self.measured(h)[vr][:, which].T, self.obs[vr][:, which].T
        X, used = self._locate(h.R[vr], Mt, mask, thr, rng, fallback, True, **kw)
        ok = np.isfinite(X).all(axis=1)
        idx = np.nonzero(which)[0]
        h.S[idx[ok]] = X[ok, : self.K]
        if self.tdoa:
            h.o[idx[ok]] = X[ok, self.K]
        placed[idx[ok]] = True
        nused[idx] = used.sum(axis=1)
        return h, placed, nused

    def place_receivers(
        self,
        h: Hypothesis,
        which: np.ndarray,
        thr: float,
        rng: np.random.Generator,
        fallback: bool = False,
        **kw,
    ) -> tuple[Hypothesis, np.ndarray, np.ndarray]:
        """Place the receivers ``which`` from the placed senders (see :meth:`place_senders`)."""
        h = h.copy()
        vs = h.placed_senders
        placed = np.zeros(self.m, dtype=bool)
        nused = np.zeros(self.m, dtype=int)
        if not which.any() or not vs.any():
            return h, placed, nused
        D = self.measured(h) - h.o[None] if self.tdoa else self.measured(h)
        Mt, mask = D[which][:, vs], self.obs[which][:, vs]
        Y, used = self._locate(h.S[vs], Mt, mask, thr, rng, fallback, False, **kw)
        ok = np.isfinite(Y).all(axis=1)
        idx = np.nonzero(which)[0]
        h.R[idx[ok]] = Y[ok]
        placed[idx[ok]] = True
        nused[idx] = used.sum(axis=1)
        return h, placed, nused

    def covariances(
        self, h: Hypothesis, inliers: np.ndarray, noise: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Receiver (m, d, d) and sender (n, d, d) covariances (m^2) and offset 1-sigma (n,)
        of the placed nodes at a final fit (:func:`.scoring.node_covariances`)."""
        from .scoring import node_covariances

        return node_covariances(h.R, h.S, h.o, inliers, noise, self.p)[:3]

    def extend(
        self, h: Hypothesis, problem: MinimalProblem, thr: float, rng: np.random.Generator
    ) -> Hypothesis:
        """Place every node a partial hypothesis lacks: senders first, then receivers."""
        kw = dict(problem.extend)
        anchors = h.placed_receivers
        missing_s = ~h.placed_senders
        h, _, _ = self.place_senders(h, missing_s, thr, rng, anchors=anchors, **kw)
        if self.tdoa:  # a sender not placed stays out entirely
            h.S[~h.placed_senders] = np.nan
            h.o[~h.placed_senders] = np.nan
        h, _, _ = self.place_receivers(h, ~anchors, thr, rng, **kw)
        return h

    def reextend(self, h: Hypothesis, thr: float, rng: np.random.Generator) -> Hypothesis:
        """Place every sender again from the receivers, then every receiver (robustly; a
        node with too few entries to check them by least squares on all of them)."""
        allS = np.ones(self.n, dtype=bool)
        h, _, _ = self.place_senders(h, allS, thr, rng, samples=30, fallback=True)
        allR = np.ones(self.m, dtype=bool)
        h, _, _ = self.place_receivers(h, allR, thr, rng, samples=30, fallback=True)
        return h

    def empty(self, problem: str = "") -> Hypothesis:
        """A hypothesis with nothing placed."""
        o = np.full(self.n, np.nan) if self.tdoa else None
        return Hypothesis(
            np.full((self.m, self.K), np.nan), np.full((self.n, self.K), np.nan), o, problem
        )
