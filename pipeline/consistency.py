"""Per-speaker consistency of a TOA matrix: is each speaker's emission time right?

In TOA mode every time of flight is measured from the speaker's ``start_s`` (or from its
arrival on the loopback channel). A wrong ``start_s``, an output latency of one speaker or
a wrong loopback channel adds one unknown constant to that speaker's column of distances.
The geometry then absorbs it silently (a 10 ms error moves microphones by decimetres) or
the column turns negative.

The check, per speaker ``j``: fit the geometry without ``j`` (through
:func:`soundgeom.solvers.calibrate`), then locate ``j`` from the fitted microphones with an
unknown constant offset ``o`` (a small least-squares problem: ``||s - r_i|| + o = d_ij``).
``o`` and its 1-sigma follow from the fit; a speaker whose offset is many sigma and more
than a few millimetres is named, and its column corrected by ``o`` when it is large.
The speaker tried first is the one whose leave-out fit explains the data best (the model
"speaker ``j`` has an unknown offset" with the smallest squared residual sum).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soundgeom.errors import SoundgeomError
from soundgeom.solvers import Geometry, calibrate

__all__ = ["CORRECT_OFFSET_M", "SIGNIFICANT", "WARN_OFFSET_M", "SpeakerOffset", "speaker_offsets"]

#: An offset is significant when it exceeds this many standard deviations ...
SIGNIFICANT = 10.0
#: ... and this many metres (a few millimetres: below, it is not worth a warning).
WARN_OFFSET_M = 0.005
#: Offsets larger than this (metres) are corrected (the column shifted by the estimate).
CORRECT_OFFSET_M = 0.02
#: At most this many speakers are tried as the faulty one (largest residuals first).
MAX_CANDIDATES = 6


@dataclass(frozen=True)
class SpeakerOffset:
    """The estimated constant offset of one speaker's column.

    Attributes
    ----------
    index : int
        Column of the speaker.
    offset_m : float
        Metres: the measured distances exceed the geometry by this much (positive: the
        speaker emitted later than its ``start_s`` says).
    sigma_m : float
        1-sigma of ``offset_m``, metres.
    rms_m : float
        RMS residual of the model "this speaker has an unknown offset" over all entries.
    """

    index: int
    offset_m: float
    sigma_m: float
    rms_m: float

    @property
    def significant(self) -> bool:
        """Many sigma and more than :data:`WARN_OFFSET_M`."""
        a = abs(self.offset_m)
        return bool(a > SIGNIFICANT * self.sigma_m and a > WARN_OFFSET_M)

    @property
    def large(self) -> bool:
        """Significant and larger than :data:`CORRECT_OFFSET_M`: worth correcting."""
        return self.significant and abs(self.offset_m) > CORRECT_OFFSET_M


def _fit(M: np.ndarray, receiver_dim: int | None, seed: int) -> Geometry | None:
    try:
        g = calibrate(M, "toa", dim=3, receiver_dim=receiver_dim, seed=seed, covariances=False)
    except (SoundgeomError, ValueError, np.linalg.LinAlgError):
        return None
    return g if np.isfinite(g.receivers).all() else None


def _noise(g: Geometry) -> float:
    v = g.noise_m if g.noise_m is not None else g.metadata.get("sigma_m")
    return float(v) if v is not None and np.isfinite(v) else 0.0


def _locate(R: np.ndarray, d: np.ndarray, guess: np.ndarray | None):
    """Position and offset of one sender from receivers ``R`` (k, 3) and distances ``d``.

    Returns (x (4,), residuals (k,), Jacobian (k, 4)) of the best of a few starts, or None.
    """
    from scipy.optimize import least_squares

    ok = np.isfinite(d)
    R, d = R[ok], d[ok]
    if len(d) < 5:  # 4 unknowns: no redundancy, no sigma
        return None
    c0 = R.mean(axis=0)
    normal = np.linalg.svd(R - c0)[2][-1]
    starts = [c0 + h * normal for h in (0.5, 2.0, 5.0, -1.0)]
    if guess is not None and np.isfinite(guess).all():
        starts.insert(0, guess)

    def fun(x):
        return np.linalg.norm(x[:3] - R, axis=1) + x[3] - d

    best = None
    for s0 in starts:
        o0 = float(np.median(d - np.linalg.norm(s0 - R, axis=1)))
        r = least_squares(fun, np.r_[s0, o0], method="lm")
        if best is None or r.cost < best.cost:
            best = r
    full = np.full(ok.shape, np.nan)
    full[ok] = best.fun
    return best.x, full, best.jac


def _model(M: np.ndarray, cols: list[int], receiver_dim, seed, guess: np.ndarray | None):
    """Fit without ``cols``, locate each of them with its own offset.

    Returns (offsets (len(cols),), sigmas, total SSE, entries) or None when not solvable.
    """
    keep = [j for j in range(M.shape[1]) if j not in cols]
    if len(keep) < 3:
        return None
    g = _fit(M[:, keep], receiver_dim, seed)
    if g is None:
        return None
    res = g.residuals if g.residuals is not None else M[:, keep] - g.distances()
    used = np.isfinite(res) & (g.inliers if g.inliers is not None else True)
    sse = float(np.sum(res[used] ** 2))
    count = int(used.sum())
    sigma_fit = _noise(g)
    R = g.receivers if g.dim == 3 else np.pad(g.receivers, ((0, 0), (0, 3 - g.dim)))
    offs, sig = [], []
    for j in cols:
        loc = _locate(R, M[:, j], None if guess is None else guess[j])
        if loc is None:
            return None
        x, r, J = loc
        k = int(np.isfinite(r).sum())
        s2 = max(sigma_fit**2, float(np.nansum(r**2)) / max(k - 4, 1))
        try:
            cov = s2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return None
        offs.append(float(x[3]))
        sig.append(float(np.sqrt(max(cov[3, 3], 0.0))))
        sse += float(np.nansum(r**2))
        count += k
    return np.array(offs), np.array(sig), sse, count


def speaker_offsets(
    M: np.ndarray,
    *,
    receiver_dim: int | None = None,
    forced: list[int] | tuple[int, ...] = (),
    column_rms: np.ndarray | None = None,
    senders: np.ndarray | None = None,
    seed: int = 0,
) -> list[SpeakerOffset]:
    """Speakers whose column of ``M`` carries an unknown constant offset.

    Parameters
    ----------
    M : ndarray, shape (m, n)
        TOA distances, metres (NaN where missing); may be negative in ``forced`` columns.
    receiver_dim : int, optional
        The microphones' dimension (passed to :func:`soundgeom.solvers.calibrate`).
    forced : sequence of int
        Columns known to be offset (e.g. negative times of flight): always estimated.
    column_rms : ndarray, shape (n,), optional
        Residual RMS per column of a fit of all of ``M`` (metres): the candidates are tried
        largest first, at most :data:`MAX_CANDIDATES` of them. Default: all columns.
    senders : ndarray, shape (n, 3), optional
        Sender positions of that fit, metres (a start for the location).
    seed : int
        Randomness of the robust estimator.

    Returns
    -------
    list of SpeakerOffset
        The forced columns (whatever their size) and each further speaker whose offset is
        significant (:attr:`SpeakerOffset.significant`), in the order found. Empty when the
        check cannot be made (too few speakers for a fit without one of them).
    """
    M = np.asarray(M, dtype=float)
    n = M.shape[1]
    found: list[SpeakerOffset] = []
    F = list(forced)
    if F:
        mdl = _model(M, F, receiver_dim, seed, senders)
        if mdl is None:
            return []
        offs, sig, sse, cnt = mdl
        rms = float(np.sqrt(sse / max(cnt, 1)))
        found += [SpeakerOffset(j, o, s, rms) for j, o, s in zip(F, offs, sig, strict=True)]
    order = list(range(n)) if column_rms is None else list(np.argsort(-np.nan_to_num(column_rms)))
    while True:
        cands = [int(j) for j in order if j not in F][:MAX_CANDIDATES]
        best = None
        for j in cands:
            mdl = _model(M, [*F, j], receiver_dim, seed, senders)
            if mdl is not None and (best is None or mdl[2] < best[1][2]):
                best = (j, mdl)
        if best is None:
            return found
        j, (offs, sig, sse, cnt) = best
        cand = SpeakerOffset(j, float(offs[-1]), float(sig[-1]), float(np.sqrt(sse / cnt)))
        if not cand.significant:
            return found
        found.append(cand)
        F.append(j)
