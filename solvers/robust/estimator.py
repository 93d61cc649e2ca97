"""The robust estimator: RANSAC over a model's minimal problems, extension, refinement.

1. **Sampling** (:class:`.sampler.BlockSampler`): complete blocks of the observation pattern
   for every minimal problem the model can solve, solved once each (block cache), every
   real solution extended to all nodes (:meth:`NodeModel.extend`) and scored with MSAC
   (:func:`solvers.ransac.ransac`, local optimisation by a short soft-L1 bundle adjustment).
2. **Polish** of the best ``keep`` hypotheses: every node placed again robustly, a soft-L1
   bundle adjustment, nodes that too few entries explain placed again, a Huber bundle
   adjustment; the lowest robust cost wins. Candidates whose soft-L1 fits coincide (one
   minimum reached from several starts) are polished once.
3. **Decisions**: the noise scale over *every* usable entry (entries of unplaced nodes count
   as unexplained, so it cannot collapse onto a consistent subset; at most a third of the
   RANSAC threshold, so model error does not pass for noise), the two-level inlier
   classification (:func:`.scoring.classify`), nodes reported NaN only when fewer inliers
   than their unknowns remain, covariances for every placed node and per-node flags.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..._threads import single_thread
from .._noise import robust_sigma
from ..errors import DegenerateError, InputError, SolveError
from ..geometry import Geometry
from ..ransac import ransac
from . import scoring
from .model import Hypothesis, MinimalProblem, NodeModel
from .sampler import BlockSampler

__all__ = ["Options", "robust_calibrate"]

#: Default RANSAC threshold (metres) when neither ``sigma`` nor ``threshold`` is given.
DEFAULT_THRESHOLD = 0.05
#: RANSAC passes at most (the threshold is re-estimated from the data between them), the
#: factor by which it must shrink to be worth a pass, and its floor (metres).
THRESHOLD_PASSES = 3
THRESHOLD_SHRINK = 0.5
MIN_THRESHOLD = 1e-6
#: The re-estimated RANSAC threshold in noise scales: hypotheses from noisy minimal
#: samples of a sparse pattern carry more than three noise scales of extension error.
RERUN_K = 10.0
#: Levenberg–Marquardt iterations of the LO-RANSAC local optimisation.
LO_ITER = 10
#: Noise estimates are floored at this fraction of the largest |M| (exact data).
SIGMA_FLOOR = 1e-10
#: Huber scale of the bundle adjustment, in units of the (raw) noise scale.
HUBER_K = 4.0
#: Loss of the final bundle adjustment (scale ``HUBER_K`` noise scales).
FINAL_LOSS = "huber"
#: The noise scale is at most this fraction of the RANSAC threshold.
NOISE_CEILING = 1 / 3
#: A node with fewer inliers than this fraction of its entries is placed again ...
WEAK_FRACTION = 0.75
#: ... and, after the Huber fit, the new place is kept when it explains this fraction.
STRONG_FRACTION = 0.9
#: Entries of a re-placed node beyond DROP_K inlier thresholds leave the Huber fit.
DROP_K = 8.0
#: Finish with the maximum-likelihood (least-squares) fit to the final inliers. Measured
#: across the real sets (docs/real-sets.md): the Huber estimate is kept.
POLISH = False
#: Entries beyond GROSS_K inlier thresholds leave the final Huber fit (a single gross
#: entry then moves nothing: the result equals the one with that entry missing).
GROSS_K = 25.0
#: With more senders than this, sampling, scoring, local optimisation and the polish of
#: the candidate hypotheses run on this many senders drawn at random; the best candidate's
#: receivers then place every sender in one vectorised pass and only that hypothesis is
#: polished on all senders. Every hypothesis is extended to all senders otherwise, which
#: made the calibration grow faster than the number of senders (issue 15: 8 x 10,000 took
#: 289 s). The real sets have at most 180 senders and are unaffected.
SUBSET_SENDERS = 500
#: Two soft-L1 fits of candidates whose residuals agree to this many noise scales on every
#: entry are one fit (the polish's LM stops at a relative cost decrease of 1e-10: fits of
#: one minimum from different starts agree to ~1e-6 noise scales on the 16 x 600
#: recording, a fit that differs by one re-placed sender by ~1e-2).
SAME_FIT = 1e-3


@dataclass
class Options:
    """Settings of :func:`robust_calibrate` (see ``toa.calibrate`` / ``tdoa.calibrate``)."""

    sigma: float | None = None
    threshold: float | None = None
    max_iter: int = 200
    confidence: float = 0.999
    seed: int | np.random.Generator | None = 0
    keep: int = 3
    #: A hypothesis in the model's frame to start from instead of sampling (a refit of an
    #: earlier solution with more parameters, e.g. receiver delays): only the polish, the
    #: final fit and the classification run.
    start: Hypothesis | None = None


def _noise(model: NodeModel, res: np.ndarray, thr: float, n_params: int = 0) -> float:
    """Noise scale over every usable entry; unexplained entries count as infinitely large.

    At most ``thr / 3`` (the RANSAC threshold is three noise scales): residuals beyond it
    are model error (e.g. 3-D data solved in 2-D), not noise, and stay outliers.
    """
    s = robust_sigma(res, model.M, n_params, SIGMA_FLOOR, observed=model.obs)
    return min(s, NOISE_CEILING * thr)


def _huber_cost(a: np.ndarray, obs: np.ndarray, c: float) -> float:
    fin = np.isfinite(a) & obs
    v = a[fin]
    cost = float(np.sum(np.where(v <= c, v**2, 2 * c * v - c**2)))
    return cost + 9 * c**2 * float(np.sum(obs & ~np.isfinite(a)))


def _replace_weak(model: NodeModel, h: Hypothesis, thr: float, rng, accept: float):
    """Place again the nodes whose entries are poorly explained (probably a wrong branch).

    A node is weak when fewer than ``WEAK_FRACTION`` of its usable entries (or fewer than
    the model's minimum) are inliers. It is placed again from the other nodes by a per-node
    RANSAC and the new place kept when it explains at least two more entries and at least
    ``accept`` of them; its entries beyond ``DROP_K`` thresholds are returned in ``drop``.
    """
    obs = model.obs
    changed = False
    drop = np.zeros(obs.shape, dtype=bool)

    def inliers(hh):
        return obs & (np.abs(model.residuals(hh)) <= thr)

    inl = inliers(h)
    nobs_s = obs.sum(axis=0)
    weak_s = ~h.placed_senders | (
        inl.sum(axis=0) < np.maximum(model.weak_sender, WEAK_FRACTION * nobs_s)
    )
    if weak_s.any() and h.placed_receivers.sum() >= model.weak_sender + 1:
        h2, placed, nused = model.place_senders(h, weak_s, thr, rng, samples=50)
        better = placed & (nused >= inl.sum(axis=0) + 2) & (nused >= accept * nobs_s)
        if better.any():
            h.S[better] = h2.S[better]
            if h.o is not None:
                h.o[better] = h2.o[better]
            changed = True
            inl = inliers(h)
            drop[:, better] |= (obs & (np.abs(model.residuals(h)) > DROP_K * thr))[:, better]
    nobs_r = obs.sum(axis=1)
    weak_r = ~h.placed_receivers | (
        inl.sum(axis=1) < np.maximum(model.weak_receiver, WEAK_FRACTION * nobs_r)
    )
    if weak_r.any() and h.placed_senders.sum() >= model.weak_receiver:
        h2, placed, nused = model.place_receivers(h, weak_r, thr, rng, samples=50)
        better = placed & (nused >= inl.sum(axis=1) + 2) & (nused >= accept * nobs_r)
        if better.any():
            h.R[better] = h2.R[better]
            changed = True
            drop[better] |= (obs & (np.abs(model.residuals(h)) > DROP_K * thr))[better]
    return h, changed, drop


def _completed_ratio(
    model: NodeModel, h: Hypothesis, inl: np.ndarray, thr: float, seed: int
) -> float:
    """Inlier fraction of a hypothesis once the nodes it left unplaced are placed.

    The adaptive stopping rule of RANSAC needs the fraction of inliers in the data (a
    lower bound of it, from the best model so far). A hypothesis extended at a tight
    threshold from a noisy minimal sample leaves nodes unplaced: their entries are then not
    evaluated, not found to be outliers, and counting them as outliers made the rule ask
    for hundreds of samples where the data have 99 % inliers (issue 15, 16 x 600 at a
    0.5 mm threshold: 200 samples, ~40 senders left out by the best hypothesis). The unplaced
    senders and receivers are placed from the placed nodes (for this count only: the
    hypothesis scored, refined and kept is unchanged), so the ratio is never below the
    hypothesis' own and the rule never asks for more samples than it did.
    """
    ps, pr = h.placed_senders, h.placed_receivers
    if ps.all() and pr.all():
        return float(np.mean(inl))
    g = np.random.default_rng(seed)  # not the sampling stream
    if not ps.all():
        h, _, _ = model.place_senders(h, ~ps, thr, g)
    if not pr.all():
        h, _, _ = model.place_receivers(h, ~h.placed_receivers, thr, g)
        if not h.placed_senders.all():
            h, _, _ = model.place_senders(h, ~h.placed_senders, thr, g)
    _, inl2 = scoring.msac(model.residuals(h), model.obs, thr)
    return float(np.mean(inl | inl2))


def _lift(model: NodeModel, h: Hypothesis, cols: np.ndarray) -> Hypothesis:
    """A hypothesis of a sender subset (:meth:`NodeModel.sender_subset`) on all senders:
    the subset's senders where they were, the others not placed."""
    out = model.empty(h.problem)
    out.R = h.R.copy()
    out.S[cols] = h.S
    if out.o is not None:
        out.o[cols] = h.o
    if h.u is not None:
        out.u = h.u.copy()
        out.e = None if h.e is None else h.e.copy()
    return out


def _soft_fit(model: NodeModel, h: Hypothesis, thr: float) -> Hypothesis:
    """First step of the polish: soft-L1 bundle adjustment of every usable entry."""
    return model.refine(h, model.obs, "soft_l1", thr / 3)


def _polish(model: NodeModel, h: Hypothesis, thr: float, opt: Options, rng):
    """Robust bundle adjustment of a soft-L1 fit (:func:`_soft_fit`): re-placement of weak
    nodes and the Huber fit. Returns (cost, hypothesis, noise, thr_in, c)."""
    obs = model.obs
    res = model.residuals(h)
    if opt.sigma:
        noise = raw = float(opt.sigma)
    else:
        noise = _noise(model, res, thr, model.free_parameters(h))
        raw = _noise(model, res, thr)
    thr_in = (
        float(opt.threshold)
        if (opt.threshold is not None and opt.sigma)
        else scoring.INLIER_K * noise
    )
    h, _, _ = _replace_weak(model, h, thr_in, rng, WEAK_FRACTION)
    c = HUBER_K * raw
    drop = np.zeros(obs.shape, dtype=bool)
    h = model.refine(h, obs, FINAL_LOSS, c)
    for _ in range(2):
        h, changed, d2 = _replace_weak(model, h, thr_in, rng, STRONG_FRACTION)
        if not changed:
            break
        drop |= d2
        h = model.refine(h, obs & ~drop, FINAL_LOSS, c)
    a = np.abs(model.residuals(h))
    return _huber_cost(a, obs, c), h, noise, thr_in, c


def _same_fit(a: np.ndarray, b: np.ndarray, scale: float) -> bool:
    """Two fits with the same residuals (to ``SAME_FIT`` noise scales) on the same entries:
    the same geometry up to the gauge (residuals do not see it)."""
    fa = np.isfinite(a)
    if not np.array_equal(fa, np.isfinite(b)):
        return False
    return bool(np.all(np.abs(a[fa] - b[fa]) <= SAME_FIT * scale))


def _polish_pool(model: NodeModel, pool: list[Hypothesis], thr: float, opt: Options, rng):
    """Polish the candidates; the lowest robust cost wins: ``(best, polishes)``.

    Every candidate is placed again (:meth:`NodeModel.reextend`) and fitted by soft-L1
    (:func:`_soft_fit`); the rest of the polish is a function of that fit (and of the
    generator's state, which the weak-node replacement draws from), so a candidate whose
    fit is one already polished (:func:`_same_fit`: RANSAC's runners-up and the passes'
    best hypotheses mostly converge to one minimum) is not polished again. Skipping one
    shifts the draws of the candidates after it; the winner was the same in every case
    measured (TOA and TDOA with missing entries and outliers, ``keep=1``).
    """
    best, fits, polishes = None, [], 0
    for h in pool:
        h = _soft_fit(model, model.reextend(h, thr, rng), thr)
        res = model.residuals(h)
        if any(_same_fit(res, r, s) for r, s in fits):
            continue
        fits.append((res, _noise(model, res, thr)))
        cand = _polish(model, h, thr, opt, rng)
        polishes += 1
        if best is None or cand[0] < best[0]:
            best = cand
    return best, polishes


def robust_calibrate(model: NodeModel, opt: Options, solver: str) -> Geometry:
    """Robust calibration of the model's measurements (see the module docstring).

    Parameters
    ----------
    model : NodeModel
        The measurement model holding the matrix (TOA, TDOA, ...).
    opt : Options
        Noise, threshold, RANSAC limits, randomness, hypotheses polished.
    solver : str
        Name recorded in ``metadata["solver"]`` (e.g. ``"tdoa.calibrate"``).

    Returns
    -------
    Geometry
        Receivers, senders (offsets), residuals, inliers, ``noise_m``, covariances
        (``receiver_cov``, ``sender_cov``, ``offset_std``), ``receiver_flags`` /
        ``sender_flags`` and ``metadata``. Nodes their inliers do not determine are NaN
        (with the reason in the flags and ``metadata["undetermined"]``).

    Raises
    ------
    SolveError
        No minimal problem has a complete block (the message says what is missing), or no
        sample gave a model.
    """
    # thousands of small dense factorizations (one per hypothesis and per placed node): a
    # multi-threaded BLAS gains nothing there and busy-waits 10-50x slower on a loaded machine
    with single_thread():
        return _robust_calibrate(model, opt, solver)


def _robust_calibrate(model: NodeModel, opt: Options, solver: str) -> Geometry:
    t0 = time.perf_counter()
    if opt.sigma is not None and (not np.isfinite(opt.sigma) or opt.sigma <= 0):
        raise InputError(f"sigma must be a positive number of metres, got {opt.sigma!r}")
    rng = opt.seed if isinstance(opt.seed, np.random.Generator) else np.random.default_rng(opt.seed)
    probe_seed = int(opt.seed) if isinstance(opt.seed, (int, np.integer)) else 0
    full = model
    cols = None
    # sample and score on a random subset of the senders (a given start is refined on all)
    if model.n > SUBSET_SENDERS and opt.start is None:
        pick = np.random.default_rng(probe_seed).permutation(model.n)[:SUBSET_SENDERS]
        cols = np.sort(pick)
        model = full.sender_subset(cols)
    sampler = BlockSampler(model.obs, model.problems(), seed=probe_seed)
    thr = (
        float(opt.threshold)
        if opt.threshold is not None
        else (3 * opt.sigma if opt.sigma else DEFAULT_THRESHOLD)
    )
    obs = model.obs
    solved: dict[tuple, list[Hypothesis]] = {}  # minimal solutions: any threshold
    cache: dict[tuple, list[Hypothesis]] = {}  # extended at the current threshold

    def solve(smp: tuple[MinimalProblem, np.ndarray, np.ndarray]) -> list[Hypothesis]:
        pb, rows, cols = smp
        key = (pb.name, tuple(rows), tuple(cols))
        if key not in solved:  # few senders repeat the blocks: each is solved once
            solved[key] = model.solve(pb, rows, cols)
        if key not in cache:
            cache[key] = [model.extend(h.copy(), pb, thr, rng) for h in solved[key]]
        return cache[key]

    def score(h: Hypothesis) -> tuple[float, np.ndarray]:
        return scoring.msac(model.residuals(h), obs, thr)

    def local(h: Hypothesis) -> Hypothesis:
        res = np.abs(model.residuals(h))
        return model.refine(h, obs & (res <= 3 * thr), "soft_l1", thr / 3, LO_ITER)

    def ratio(h: Hypothesis, inl: np.ndarray) -> float:
        return _completed_ratio(model, h, inl, thr, probe_seed)

    thr0 = thr
    pool: list[Hypothesis] = []  # the best hypotheses of every pass compete at the end
    iterations = solved_samples = passes = 0
    if opt.start is not None:
        pool.append(opt.start.copy())
    for _ in range(THRESHOLD_PASSES if opt.start is None else 0):
        try:
            rs = ransac(
                sampler.draw,
                solve,
                score,
                sample_size=sampler.sample_size,
                max_iter=opt.max_iter,
                confidence=opt.confidence,
                seed=rng,
                keep=opt.keep,
                local=local,
                inlier_ratio=ratio,
            )
        except DegenerateError as exc:
            cause = f"; the last block failed with: {model.last_error}" if model.last_error else ""
            raise DegenerateError(f"{exc}{cause}") from exc
        pool += [rs.model] + [c[1] for c in rs.runners_up]
        iterations, solved_samples, passes = (
            iterations + rs.iterations,
            solved_samples + rs.solved,
            passes + 1,
        )
        if opt.threshold is not None or opt.sigma:
            break
        # The default threshold assumes centimetre noise. Where the data are far more
        # precise, MSAC at it cannot tell a hypothesis that fits every good entry to the
        # noise from one that fits a few gross entries exactly at the price of millimetres
        # elsewhere (a dead channel's stray picks): sample again at RERUN_K noise scales
        # of the best hypothesis until the threshold settles.
        res = model.residuals(rs.model)
        sig = _noise(model, res, thr, model.free_parameters(rs.model))
        new = max(RERUN_K * sig, MIN_THRESHOLD)
        if new > THRESHOLD_SHRINK * thr:
            break
        thr = new
        cache.clear()
    thr_ransac, thr = thr, thr0  # the selection used the data's threshold; the polish as before
    t_ransac = time.perf_counter() - t0
    best, polishes = _polish_pool(model, pool, thr, opt, rng)
    if cols is not None:  # the best candidate's receivers place every sender
        model, h = full, _lift(full, best[1], cols)
        best, _ = _polish_pool(model, [h], thr, opt, rng)
        polishes += 1
    obs = model.obs
    _, h, noise, thr_in, huber_c = best
    # final fit without the gross entries: a single gross entry then moves nothing
    res = model.residuals(h)
    gross = obs & (np.abs(np.nan_to_num(res, nan=0.0)) > GROSS_K * thr_in)
    if gross.any():
        h = model.refine(h, obs & ~gross, FINAL_LOSS, huber_c)
        res = model.residuals(h)
    if not opt.sigma:
        noise = _noise(model, res, thr, model.free_parameters(h))
    fixed = float(opt.threshold) if (opt.threshold is not None and opt.sigma) else None
    inl, s_r, s_s = scoring.classify(res, obs, noise, fixed)
    if POLISH:
        h = model.refine(h, inl, "linear", 1.0)
        res = model.residuals(h)
        inl, s_r, s_s = scoring.classify(res, obs, noise, fixed)
    und_r, flags_r = scoring.node_flags(
        inl, model.observed, h.placed_receivers, model.receiver_unknowns, s_r, noise, axis=1
    )
    und_s, flags_s = scoring.node_flags(
        inl, model.observed, h.placed_senders, model.sender_unknowns, s_s, noise, axis=0
    )
    if und_r.any() or und_s.any():
        h.R[und_r], h.S[und_s] = np.nan, np.nan
        if h.o is not None:
            h.o[und_s] = np.nan
        res = model.residuals(h)
        inl &= np.isfinite(res)
    if not inl.any():
        raise SolveError("no inliers left after bundle adjustment")
    if model.planar:  # the receivers' plane is x_d = 0 from the solvers on
        h.R[h.placed_receivers, -1] = 0.0
    rc, sc, ostd = model.covariances(h, inl, noise)
    far = scoring.range_undetermined(h.R, h.S, sc)
    for j in np.nonzero(far)[0]:
        flags_s[j] = "range undetermined, direction only" + (
            f"; {flags_s[j]}" if flags_s[j] else ""
        )
    extra = model.extra_fields(h, inl, noise)
    h = model.restore(h)
    used = np.abs(res[inl])
    undetermined = {
        "receivers": {int(i): flags_r[i] for i in np.nonzero(~h.placed_receivers)[0]},
        "senders": {int(j): flags_s[j] for j in np.nonzero(~h.placed_senders)[0]},
    }
    return Geometry(
        receivers=h.R,
        senders=h.S,
        offsets=h.o,
        receiver_dim=model.p,
        residuals=res,  # the model's normalisation leaves residuals unchanged
        inliers=inl,
        receiver_cov=rc,
        sender_cov=sc,
        offset_std=ostd,
        noise_m=float(noise),
        receiver_flags=flags_r,
        sender_flags=flags_s,
        **extra,
        metadata={
            "solver": solver,
            "minimal_problem": h.problem,
            "minimal_problems_drawn": dict(sampler.drawn),
            "ransac_iterations": iterations,
            "ransac_solved": solved_samples,
            "ransac_passes": passes,
            "polish_candidates": len(pool),
            "polishes": polishes,
            "ransac_senders": model.n if cols is None else len(cols),
            "ransac_threshold_m": thr_ransac,
            "inlier_threshold_m": scoring.INLIER_K * noise if fixed is None else fixed,
            "sigma_m": float(noise),
            "huber_scale_m": huber_c,
            "sigma_estimated": not opt.sigma,
            "rms_inlier_residual_m": float(np.sqrt(np.mean(used**2))),
            "inlier_fraction": float(inl.sum() / max(model.observed.sum(), 1)),
            "screened_entries": int(model.screened.sum()),
            "gross_entries": int(gross.sum()),
            "undetermined": undetermined,
            "weak_nodes": {
                "receivers": {i: f for i, f in enumerate(flags_r) if f},
                "senders": {j: f for j, f in enumerate(flags_s) if f},
            },
            "time_ransac_s": t_ransac,
            "time_s": time.perf_counter() - t0,
        },
    )
