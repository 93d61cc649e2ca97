"""TDOA self-calibration of microphones on asynchronous devices (issue 13).

Model
-----
Microphone ``i`` records on device ``d = d(i)``, whose clock starts ``u_d`` (metres, a time
times the speed of sound) after the reference device's and runs ``1 + eps_d`` times as fast:

.. math::

    z_{ij} = (1 + \\varepsilon_d)\\,(\\|r_i - s_j\\| + o_j) + u_d ,

with ``o_j`` the emission time of sound ``j`` on the reference clock (metres). Device 0 is
the reference (``u_0 = eps_0 = 0``). With one microphone per device and no drift this is
TDOA with both receiver and sender offsets.

Identifiability
---------------
The channels of one device share one clock, so the differences ``z_ij - z_i'j`` within a
device are true TDOAs; the devices' clocks are tied together only through the geometry.
Counting unknowns, ``m n`` entries must exceed ``d m + (d + 1) n + (K - 1)(1 + drift)``
minus the ``d (d + 1) / 2`` rigid gauge. This solver also needs, for its initialisation, a
complete minimal TDOA block (9 microphones and 5 sounds in 3-D, 7 x 4 in 2-D, or one of
the polynomial blocks 7 x 6 / 6 x 8; see :mod:`solvers.tdoa.calibrate`) and every device
sharing at least ``MIN_SHARED`` sounds with the reference device. With drift the
emission times must spread: the drift is seen only through ``eps_d o_j`` varying across
sounds (sounds over the whole recording, not in one burst). Fewer microphones, sounds or
shared sounds are refused with :class:`InputError`. Example: 4 devices x 2 microphones
(m = 8) with 30 sounds in 3-D: 240 entries, 24 + 120 + 6 - 6 = 144 unknowns.

Initialisation (no starting guess)
----------------------------------
1. **Coarse clocks**: for each device and the reference, the arrival differences
   ``z_ij - z_kj`` (``i`` on the device, ``k`` on the reference) equal
   ``u_d + eps_d (o_j + ||r_k - s_j||) + TDOA``, with the TDOA bounded by the distance of
   the two microphones; a robust straight-line fit against ``z_kj`` (slope: drift, only
   with ``drift=True``; intercept: offset) over all such pairs gives ``u_d`` and ``eps_d``
   to within about the array's size.
2. **Alternation**: the robust TDOA estimator (:func:`solvers.robust.robust_calibrate`)
   runs with :class:`AsyncTdoaModel`, whose hypotheses carry the device clocks: the
   minimal problems are those of :class:`TdoaModel` on the clock-corrected matrix, and
   every refinement (local optimisation, polish) is the joint bundle adjustment with the
   device offsets (and drifts). A first pass with a wide threshold
   (:data:`COARSE_THRESHOLD`) repairs the coarse clocks; a second pass from its clocks
   with the caller's settings gives the result.
3. **Restarts**: with a single microphone per device (every microphone and every sound
   with its own unknown offset) the two passes run :data:`RESTARTS` times with different
   seeds and the lowest Huber cost at one common scale wins.
"""

from __future__ import annotations

import numpy as np

from .._input import check_entries
from ..errors import InputError
from ..geometry import Geometry
from ..refine.schur import refine_nodes
from ..robust import Hypothesis, Options, robust_calibrate
from ..robust.estimator import _huber_cost
from ..robust.scoring import node_covariances
from ._common import check_dim
from .calibrate import TdoaModel, _check_Z

__all__ = ["AsyncTdoaModel", "calibrate_devices", "coarse_clocks"]

#: Sounds a device must share with the reference device (coarse clock fit).
MIN_SHARED = 4
#: RANSAC threshold of the first pass (metres): the coarse clocks are off by up to about
#: the array's size.
COARSE_THRESHOLD = 0.5
#: Passes of the alternation after the coarse pass.
PASSES = 1
#: Independent runs (seeds) when every device has a single microphone (the xtdoa set-up:
#: unknown offsets of every microphone and sound); the lowest robust cost wins. Measured
#: on pyramic subsets (12 microphones x 23 directions, docs/async.md): one run in three
#: ended in a wrong minimum (19 cm against 2 mm from another seed).
RESTARTS = 3


def _device_index(devices, m: int) -> tuple[np.ndarray, list[str]]:
    """Device of each receiver as 0..K-1 (first-seen order: receiver 0's device is 0)."""
    d = list(devices) if devices is not None else []
    if len(d) != m:
        raise InputError(f"devices must have one entry per receiver ({m}), got {len(d)}")
    names: list = []
    idx = np.empty(m, dtype=int)
    for i, v in enumerate(d):
        key = v.item() if isinstance(v, np.generic) else v
        if key not in names:
            names.append(key)
        idx[i] = names.index(key)
    return idx, [str(v) for v in names]


def coarse_clocks(Z: np.ndarray, dev: np.ndarray, drift: bool) -> tuple[np.ndarray, np.ndarray]:
    """Coarse device offsets (metres) and drifts from inter-device arrival differences.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        Measurements, metres (NaN missing).
    dev : ndarray of int, shape (m,)
        Device of each receiver, 0 = reference.
    drift : bool
        Fit the drift (slope) too.

    Returns
    -------
    u, eps : ndarray, shape (K,)
        Reference entries 0.

    Raises
    ------
    InputError
        A device shares fewer than :data:`MIN_SHARED` sounds with the reference.
    """
    K = int(dev.max()) + 1
    u, e = np.zeros(K), np.zeros(K)
    ref = np.flatnonzero(dev == 0)
    for d in range(1, K):
        xs, ws = [], []
        for i in np.flatnonzero(dev == d):
            for k in ref:
                ok = np.isfinite(Z[i]) & np.isfinite(Z[k])
                xs.append(Z[k, ok])
                ws.append(Z[i, ok] - Z[k, ok])
        x, w = np.concatenate(xs), np.concatenate(ws)
        shared = int((np.isfinite(Z[dev == d]).any(0) & np.isfinite(Z[ref]).any(0)).sum())
        if shared < MIN_SHARED:
            raise InputError(
                f"device {d} shares {shared} sounds with the reference device; at least "
                f"{MIN_SHARED} are needed to tie its clock to the reference"
            )
        if drift and np.ptp(x) > 0:
            # robust line: least squares, then twice on the entries within 3 MAD
            keep = np.ones(x.size, dtype=bool)
            for _ in range(3):
                A = np.column_stack([np.ones(keep.sum()), x[keep] - x.mean()])
                c = np.linalg.lstsq(A, w[keep], rcond=None)[0]
                r = w - c[0] - c[1] * (x - x.mean())
                s = 1.4826 * np.median(np.abs(r)) + 1e-12
                keep = np.abs(r) <= 3 * s
                if keep.sum() < 3:
                    break
            e[d] = c[1]
            u[d] = c[0] - c[1] * x.mean()
        else:
            u[d] = float(np.median(w))
    return u, e


class AsyncTdoaModel(TdoaModel):
    """``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` (devices with their own clocks).

    The measurements are centred per column (as :class:`TdoaModel`, after removing the
    starting clocks ``u0``, ``e0``); the hypotheses carry the absolute device offsets
    ``u`` and drifts ``e``. Placement of nodes works on the clock-corrected matrix,
    refinement is the joint bundle adjustment with the device parameters.
    """

    name = "tdoa-async"

    def __init__(
        self,
        Z: np.ndarray,
        dim: int,
        receiver_dim: int | None,
        devices: np.ndarray,
        drift: bool,
        u0: np.ndarray,
        e0: np.ndarray,
    ) -> None:
        self.dev = np.asarray(devices, dtype=int)
        self.drift = bool(drift)
        self.u0, self.e0 = np.asarray(u0, float), np.asarray(e0, float)
        self.ndev = int(self.dev.max()) + 1
        Z = np.asarray(Z, dtype=float)
        self.raw_shift = np.zeros(Z.shape[1])
        super().__init__(Z, dim, receiver_dim)

    def prepare(self, Z: np.ndarray) -> np.ndarray:
        """Centre each column of the matrix corrected by the starting clocks (``self.M``,
        what the minimal solvers and the screening see); the raw matrix is kept."""
        self.Z = Z
        Zc = (Z - self.u0[self.dev][:, None]) / (1 + self.e0[self.dev])[:, None]
        return super().prepare(Zc)  # also sets self.shift (medians of the columns)

    def sender_subset(self, cols: np.ndarray) -> AsyncTdoaModel:
        """The model on the senders ``cols`` (raw matrix and shifts sliced too)."""
        sub = super().sender_subset(cols)
        sub.Z = self.Z[:, cols]
        sub.raw_shift = self.raw_shift[cols]
        return sub

    def _raw(self) -> np.ndarray:
        return self.Z

    def measured(self, h: Hypothesis) -> np.ndarray:
        """The matrix with the hypothesis' clocks removed, centred as the TDOA model's."""
        u, e = h.u[self.dev][:, None], h.e[self.dev][:, None]
        return (self._raw() - u) / (1 + e) - self.shift[None]

    def residuals(self, h: Hypothesis, M: np.ndarray | None = None) -> np.ndarray:
        """Measured minus modelled, (m, n) metres (``M``: prepared, as ``self.M``)."""
        if M is None:
            Zr = self.Z
        else:
            Zr = (M + self.shift[None]) * (1 + self.e0[self.dev])[:, None]
            Zr = Zr + self.u0[self.dev][:, None]
        dist = np.linalg.norm(h.R[:, None] - h.S[None], axis=2)
        f = (1 + h.e[self.dev])[:, None]
        pred = f * (dist + (h.o + self.shift)[None]) + h.u[self.dev][:, None]
        return Zr - pred

    def refine(
        self, h: Hypothesis, mask: np.ndarray, loss: str, f_scale: float, max_iter: int = 100
    ) -> Hypothesis:
        """Joint robust bundle adjustment with the device offsets (and drifts)."""
        fit = refine_nodes(
            self._raw(),
            h.R,
            h.S,
            h.o + self.shift,
            mask,
            receiver_dim=self.p,
            loss=loss,
            f_scale=f_scale,
            max_iter=max_iter,
            devices=self.dev,
            device_offsets=h.u,
            device_drift=h.e,
            drift=self.drift,
        )
        return Hypothesis(
            fit.receivers,
            fit.senders,
            fit.offsets - self.shift,
            h.problem,
            fit.device_offsets,
            fit.device_drift,
        )

    def solve(self, problem, rows, cols) -> list[Hypothesis]:
        """TDOA minimal problems on the matrix corrected by the starting clocks."""
        out = super().solve(problem, rows, cols)
        for h in out:
            h.u, h.e = self.u0.copy(), self.e0.copy()
        return out

    def empty(self, problem: str = "") -> Hypothesis:
        """Nothing placed; the starting clocks."""
        h = super().empty(problem)
        h.u, h.e = self.u0.copy(), self.e0.copy()
        return h

    @property
    def device_unknowns(self) -> int:
        """Free device parameters (offsets and, with drift, drifts of K - 1 devices)."""
        return (self.ndev - 1) * (2 if self.drift else 1)

    def free_parameters(self, h: Hypothesis) -> int:
        """Node parameters plus the device parameters."""
        return super().free_parameters(h) + self.device_unknowns

    def covariances(self, h: Hypothesis, inliers: np.ndarray, noise: float):
        """Node covariances with the device parameters as nuisance (joint information)."""
        k = self.ndev
        rc, sc, ostd, dc = node_covariances(
            h.R, h.S, h.o + self.shift, inliers, noise, self.p,
            devices=self.dev, n_devices=k, drift=self.drift, device_offsets=h.u,
            device_drift=h.e,
        )  # fmt: skip
        us, es = np.zeros(k), np.zeros(k)
        if dc is not None:
            sd = np.sqrt(np.maximum(np.diag(dc), 0.0))
            us[1:] = sd[: k - 1]
            if self.drift:
                es[1:] = sd[k - 1 :]
        else:
            us[1:] = es[1:] = np.nan
        self._dev_std = (us, es)
        return rc, sc, ostd

    def extra_fields(self, h: Hypothesis, inliers: np.ndarray, noise: float) -> dict:
        """Device fields of the final geometry (clocks and their 1-sigma)."""
        us, es = getattr(self, "_dev_std", (np.full(self.ndev, np.nan),) * 2)
        return {
            "receiver_devices": self.dev,
            "device_offsets": h.u.copy(),
            "device_drift": h.e.copy(),
            "device_offset_std": us,
            "device_drift_std": es,
        }


def calibrate_devices(
    Z: np.ndarray,
    devices,
    *,
    drift: bool = False,
    dim: int = 3,
    receiver_dim: int | None = None,
    sigma: float | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
) -> Geometry:
    """Robust self-calibration of microphones on asynchronous devices (no starting guess).

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        Arrival times times the speed of sound, metres, each row on its device's clock
        (NaN missing); may contain gross outliers.
    devices : sequence, length m
        Device of each receiver (any hashable labels); the device of receiver 0 is the
        time reference.
    drift : bool
        Estimate each device's clock drift (else 0).
    dim, receiver_dim, sigma, threshold, max_iter, confidence, seed, keep
        As in :func:`solvers.tdoa.calibrate`.

    Returns
    -------
    Geometry
        As :func:`solvers.tdoa.calibrate` (offsets on the reference clock), plus
        ``receiver_devices``, ``device_names``, ``device_offsets`` (metres),
        ``device_drift`` and their 1-sigma ``device_offset_std`` / ``device_drift_std``.

    Raises
    ------
    InputError
        Bad shapes or devices, fewer microphones / sounds than a minimal TDOA block, more
        unknowns than entries, a device sharing too few sounds with the reference (see
        the module docstring, *Identifiability*).
    SolveError
        No hypothesis could be found.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> R, S = rng.uniform(-2, 2, (10, 3)), rng.uniform(-3, 3, (30, 3))
    >>> o = np.linspace(0, 20000, 30)                     # sounds over 60 s
    >>> dev = np.repeat(np.arange(5), 2)
    >>> u, eps = np.r_[0, 300, -900, 1500, 50.0], np.r_[0, 2e-5, -3e-5, 1e-5, 4e-5]
    >>> D = np.linalg.norm(R[:, None] - S[None], axis=2)
    >>> Z = (1 + eps[dev])[:, None] * (D + o) + u[dev][:, None]
    >>> g = calibrate_devices(Z, dev, drift=True)
    >>> bool(np.abs(g.device_offsets - u).max() < 1e-6)
    True
    >>> bool(np.abs(g.device_drift - eps).max() < 1e-9)
    True
    """
    K = check_dim(dim)
    Z = _check_Z(Z)
    m, n = Z.shape
    dev, names = _device_index(devices, m)
    p = None
    if receiver_dim is not None and int(receiver_dim) < K:
        p = int(receiver_dim)
        if p != K - 1:
            raise InputError(f"receiver_dim={p} needs dim={p + 1}, got dim={K}")
    ndev = int(dev.max()) + 1
    nq = (ndev - 1) * (2 if drift else 1)
    probe = TdoaModel(np.where(np.isfinite(Z), 0.0, np.nan), K, p)
    if not any(pb.rows <= m and pb.cols <= n for pb in probe.problems()):
        raise InputError(
            f"too few microphones or sounds for calibration of asynchronous devices in "
            f"{K}-D: need at least {probe.too_few()}; got {m} x {n}"
        )
    check_entries(Z, K, p, nq, tdoa=True, what="the device clocks",
                  nodes=f"{m} microphones, {n} sounds, {ndev} devices"
                  + (" with drift" if drift else ""),
                  hint=": more microphones per device or more sounds are needed")  # fmt: skip
    # with drift, every run starts twice: from the coarse clocks' drift (the slope of the
    # inter-device arrival differences over time) and from no drift; the lower robust
    # cost wins. The slope is biased when the sources move smoothly (the delay between two
    # devices' microphones trends as a drift would): measured on ``synth talker --devices
    # 3`` (12 microphones, 8 s, ambient frames, issue 17) it started at -77 and -176 ppm
    # (true 2 and 16) and the fit ended 1.5 m off, against 2.1 mm from no drift
    starts = [coarse_clocks(Z, dev, bool(drift))]
    if drift:
        starts.append(coarse_clocks(Z, dev, False))
    steps = [
        (COARSE_THRESHOLD if threshold is None else max(threshold, COARSE_THRESHOLD), None)
    ] * (1 + PASSES - 1) + [(threshold, sigma)]
    runs = RESTARTS if ndev == m else 1
    fits = []
    for r in range(runs):
        seed_r = seed + 7919 * r if isinstance(seed, (int, np.integer)) else seed
        for u0, e0 in starts:
            for thr, sig in steps:
                model = AsyncTdoaModel(Z, K, p, dev, bool(drift), u0, e0)
                opt = Options(sig, thr, max_iter, confidence, seed_r, keep)
                g = robust_calibrate(model, opt, "tdoa.calibrate_devices")
                u0, e0 = g.device_offsets, g.device_drift
            fits.append(g)
    # the lowest Huber cost at one scale (the smallest of the runs'); a residual of an
    # entry a run left unexplained counts as 3 scales
    c = min(float(f.metadata["huber_scale_m"]) for f in fits)
    obs = np.isfinite(Z)
    costs = [_huber_cost(np.abs(f.residuals), obs, c) for f in fits]
    best = int(np.argmin(costs))
    g = fits[best]
    g.device_names = names
    g.metadata["devices"] = {
        "names": names,
        "drift": bool(drift),
        "coarse_threshold_m": COARSE_THRESHOLD,
        "restarts": runs,
        "drift_starts": len(starts),
        "restart_costs": [float(v) for v in costs],
        "restart_chosen": best,
    }
    return g
