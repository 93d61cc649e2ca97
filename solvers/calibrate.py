"""One entry for robust calibration: the sub-model is chosen by the evidence of the data.

:func:`calibrate` fits every sub-model that the measurement model and the matrix size
allow — all nodes in ``dim`` dimensions, receivers coplanar (or collinear), senders
coplanar (TOA is symmetric in its two roles), every node in one plane (a 2-D scene in a
3-D room) — with :func:`soundgeom.solvers.toa.calibrate`
or :func:`soundgeom.solvers.tdoa.calibrate`, and keeps the one with the lowest
information criterion

.. math::

    C = \\sum_{ij \\,\\mathrm{observed}} \\min\\big((r_{ij} / \\hat\\sigma)^2,\\ T^2\\big)
        + k \\log N,

where ``r`` are the residuals of the fit (an observed entry the fit left unexplained, e.g.
of a node it could not place, counts ``T^2``), ``k`` its free parameters (node coordinates
and offsets minus the rigid gauge), ``N`` the number of observed entries, ``T = 3`` the
truncation that bounds the influence of gross outliers (Torr's robust GRIC), and
``sigma_hat`` one noise scale for all candidates: the smallest degrees-of-freedom corrected
robust noise estimate among them (the model that explains the data best defines the
noise; a wrong model only inflates its own estimate). Nested models that fit equally well
(coplanar receivers are a special case of 3-D) are then separated by ``log N`` per extra
parameter, the Bayesian information criterion's price.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from soundgeom.errors import DegenerateError, InputError, SolveError, SoundgeomError

from ._noise import free_parameters, robust_sigma
from .geometry import Geometry

__all__ = ["MODELS", "calibrate"]

log = logging.getLogger("soundgeom")

#: Every value :func:`calibrate` may write to ``Geometry.model``.
MODELS = (
    "toa",
    "toa-receivers-planar",
    "toa-receivers-collinear",
    "toa-senders-planar",
    "toa-senders-collinear",
    "tdoa",
    "tdoa-receivers-planar",
    "tdoa-receivers-collinear",
    "tdoa-async",
    "tdoa-async-receivers-planar",
    "tdoa-async-drift",
    "tdoa-async-drift-receivers-planar",
    "toa-planar-scene",
    "tdoa-planar-scene",
    "tdoa-async-planar-scene",
    "tdoa-async-drift-planar-scene",
)
#: Flag of every sender of a collinear-receiver fit in 3-D: the data (distances to points
#: on a line) fix each sender's position along the line and its distance from it, not the
#: angle about it.
ROTATION_FLAG = (
    "rotation about the microphone axis undetermined (position along the axis and distance "
    "from it only)"
)
#: Truncation of the squared normalized residual, in noise standard deviations.
TRUNCATION = 3.0
#: The TDOA lower-dimensional fit is tried only when the full fit failed or its receivers
#: are thinner than this (smallest / largest principal spread). It is a cost gate only,
#: the choice is made by the criterion; 3-D arrays (data1: 0.42) are far above it.
TDOA_THIN = 0.15
#: Receiver delays (``receiver_delays="auto"``) are a candidate only when the data
#: determine them: every delay's 1-sigma (from the joint information) at most
#: DELAY_INFLATION times ``sigma / sqrt(n_i)``, the 1-sigma it would have as the only
#: unknown of its row (``n_i`` inlier entries); the criterion then decides. The ratio
#: measures how much a delay trades against the receiver's position, whatever the noise
#: and the number of senders. Measured (docs/real-sets.md): Pyramic 2.7 (senders in every
#: azimuth); data1 45 and its 55-chirp subsets 40-51 (the speaker moves inside the array,
#: so every microphone hears it from one side, the mean of its unit directions 0.60-0.94
#: long); random synthetic scenes, 1 mm noise: TDOA 10 x 30 4.3, TOA 8 x 40 6.2 and 8 x 20
#: 18 (the common part of TOA delays is a latency, weakly fixed by the data); senders on
#: one side 2,700. Without this gate the criterion took delays of up to 42 and 32 cm on two
#: of the 8 data1 subsets (8.6 -> 15.4 cm and 7.2 -> 21.3 cm microphone RMS).
DELAY_INFLATION = 10.0
#: ... and only when every delay is below DELAY_MAX_FRACTION of the receivers' RMS spread:
#: a channel's latency or acoustic centre is small against the array (Pyramic: 5 mm at a
#: 0.12 m spread, 0.04); delays as large as the array are model error absorbed (measured:
#: 3-D data fitted in 2-D took delays of up to 4.6 m at a 2 m spread).
DELAY_MAX_FRACTION = 0.25
_SUFFIX = {1: "collinear", 2: "planar"}
#: A planar-scene TOA fit whose receivers are all within LINE_K of their 1-sigma of their
#: best-fit line does not determine its receivers' second coordinate: the collinear model
#: (fewer parameters, the same data) covers it and the planar scene is not a candidate.
#: Measured: dEchorate's 5-microphone linear arrays (array 3: 0.8 vs 1.4 mm residual, the
#: planar fit 62 cm off, its receivers within 1 sigma of a line).
LINE_K = 3.0


@dataclass
class _Candidate:
    name: str
    fit_dim: int  # dimension of the fit
    receiver_dim: int | None  # of the fitted rows (None: full)
    swapped: bool  # rows of the fit are the senders
    scene_dim: int | None = None  # every node in a subspace of this dimension
    drift: bool | None = None  # asynchronous devices: fit the clock drift
    latency: bool = False  # TOA: one common delay fitted (latency="auto")


def _candidates(model: str, dim: int, receiver_dim: int | None, m: int, n: int) -> list[_Candidate]:
    """Sub-models to try, simplest first (ties go to the earlier one)."""
    if receiver_dim is not None:  # the user's word: only that model
        if receiver_dim >= dim:
            return [_Candidate(model, dim, None, False)]
        name = f"{model}-receivers-{_SUFFIX[receiver_dim]}"
        return [_Candidate(name, receiver_dim + 1, receiver_dim, False)]
    out = []
    for p in range(1, dim):
        out.append(_Candidate(f"{model}-receivers-{_SUFFIX[p]}", p + 1, p, False))
        if model == "toa" and p == dim - 1:
            out.append(_Candidate(f"toa-senders-{_SUFFIX[p]}", p + 1, p, True))
    if model == "tdoa":  # no TDOA solver for collinear receivers in 3-D
        out = [c for c in out if c.fit_dim == dim]
    if dim == 3:  # every node in one plane: the 2-D model, padded
        out.append(_Candidate(f"{model}-planar-scene", 2, None, False, scene_dim=2))
    return [*out, _Candidate(model, dim, None, False)]


def _swap(g: Geometry) -> Geometry:
    """Exchange the roles of receivers and senders (TOA is symmetric in them)."""
    t = lambda a: None if a is None else a.T  # noqa: E731
    return Geometry(
        receivers=g.senders, senders=g.receivers, residuals=t(g.residuals),
        inliers=t(g.inliers), receiver_cov=g.sender_cov, sender_cov=g.receiver_cov,
        receiver_names=g.sender_names, sender_names=g.receiver_names, noise_m=g.noise_m,
        receiver_flags=g.sender_flags, sender_flags=g.receiver_flags, metadata=g.metadata,
        latency_m=g.latency_m, latency_std_m=g.latency_std_m,
    )  # fmt: skip


def _sigma(res: np.ndarray, inliers: np.ndarray | None, k: int, M: np.ndarray) -> float:
    """Noise estimate of one fit, metres: ``sqrt(sum r^2 / (N - k))`` over its inliers.

    The exact degrees-of-freedom correction matters: a 7 x 4 table fit has 28 entries and
    23 free parameters. Falls back to the robust estimate when the fit has no spare
    equations.
    """
    use = np.isfinite(res) if inliers is None else inliers & np.isfinite(res)
    dof = int(use.sum()) - k
    if dof < 1:
        return robust_sigma(res, M, k)
    low = robust_sigma(np.zeros(1), M)  # the floor of exact data
    return max(float(np.sqrt(np.sum(res[use] ** 2) / dof)), low)


def _thickness(points: np.ndarray) -> float:
    """Smallest over largest principal spread of the finite points (0: flat)."""
    X = points[np.isfinite(points).all(axis=1)]
    if len(X) < 3:
        return 0.0
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0


def _covariances(g: Geometry, model: str, noise: float) -> None:
    """Fill missing node covariances from the Gauss–Newton information at the estimate.

    Only the placed nodes and the inlier entries enter; unplaced nodes get NaN.
    """
    from .refine import crlb

    if g.receiver_cov is not None and g.sender_cov is not None:
        return
    okr = np.isfinite(g.receivers).all(axis=1)
    oks = np.isfinite(g.senders).all(axis=1)
    if g.offsets is not None:
        oks &= np.isfinite(g.offsets)
    sub = Geometry(
        g.receivers[okr],
        g.senders[oks],
        offsets=None if g.offsets is None else g.offsets[oks],
        receiver_dim=g.receiver_dim,
    )
    mask = g.inliers[np.ix_(okr, oks)]
    b = crlb(sub, model, sigma=noise, mask=mask)
    d = g.dim
    g.receiver_cov = np.full((g.m, d, d), np.nan)
    g.sender_cov = np.full((g.n, d, d), np.nan)
    g.receiver_cov[okr], g.sender_cov[oks] = b.receiver_cov, b.sender_cov
    if g.offsets is not None and b.offset_std is not None and g.offset_std is None:
        g.offset_std = np.full(g.n, np.nan)
        g.offset_std[oks] = b.offset_std


def calibrate(
    M: np.ndarray,
    model: str = "toa",
    *,
    dim: int = 3,
    receiver_dim: int | None = None,
    sigma: float | None = None,
    threshold: float | None = None,
    max_iter: int = 200,
    confidence: float = 0.999,
    seed: int | np.random.Generator | None = 0,
    keep: int = 3,
    covariances: bool = True,
    devices: Any = None,
    drift: bool = False,
    latency: bool | str = False,
    receiver_delays: bool | str = "auto",
) -> Geometry:
    """Robust self-calibration of a TOA or TDOA matrix, the sub-model chosen by evidence.

    Parameters
    ----------
    M : ndarray, shape (m, n)
        Metres, rows = receivers (microphones), columns = senders (speakers, sound events),
        NaN where missing; may hold gross outliers. TOA: distances ``||r_i - s_j||``.
        TDOA: ``||r_i - s_j|| + o_j`` (arrival time times the speed of sound).
    model : {"toa", "tdoa"}
        The measurement model.
    dim : int
        Dimension of the space (3: a room, 2: a plane).
    receiver_dim : int, optional
        The receivers' dimension when known: ``dim`` (general position), ``dim - 1``
        (coplanar in 3-D), ``1`` (collinear; TOA only: TDOA has no solver for collinear
        receivers, nor for planar ones in 2-D). Obeyed: only that model is fitted.
        Default: every sub-model the matrix size allows is fitted and the criterion of
        :mod:`soundgeom.solvers.calibrate` chooses.
    sigma : float, optional
        Measurement noise standard deviation, metres; also the criterion's noise scale.
        Estimated from the residuals when omitted.
    threshold, max_iter, confidence, seed, keep
        Passed on to :func:`soundgeom.solvers.toa.calibrate` /
        :func:`soundgeom.solvers.tdoa.calibrate` (RANSAC threshold in metres, samples,
        confidence, randomness, hypotheses refined).
    covariances : bool
        Fill ``receiver_cov`` / ``sender_cov`` (m^2) from the Gauss–Newton information at
        the estimate (noise ``noise_m``, inlier entries) when the solver did not.
    devices : sequence, length m, optional
        TDOA only: the device (recorder) of each receiver when the receivers are on
        devices with their own clocks (unknown start offsets, optionally drift; receiver
        0's device is the time reference). Fitted by
        :func:`soundgeom.solvers.tdoa.devices.calibrate_devices` (model ``"tdoa-async"``;
        see there for how many microphones, devices and sounds are needed). The result
        carries ``device_names``, ``device_offsets`` (metres), ``device_drift`` and their
        1-sigma.
    drift : bool or None
        With ``devices``: estimate each device's clock drift too. None: chosen by the
        criterion, like the sub-model — every candidate is fitted without and with drift
        (the latter named ``tdoa-async-drift...``), the drift's ``K - 1`` parameters
        paying ``log N`` each.
    latency : bool or "auto"
        TOA only: estimate one delay common to every entry,
        ``M_ij = ||r_i - s_j|| + l`` (a sound card's output-to-input latency times the
        speed of sound; :mod:`soundgeom.solvers.toa.latency`), in every candidate (one more
        free parameter). The result carries ``latency_m`` and ``latency_std_m`` (metres).
        ``"auto"``: every sub-model is fitted without and with it, and the criterion
        chooses among all of them (the latency one more parameter): the sub-model is
        chosen on the data with their delay explained, which matters most for collinear
        receivers, where a latency left out is only absorbed by the freer 3-D model
        (recorded in ``metadata["model_choice"]["latency"]``: the chosen sub-model's cost
        without and with it). Default False: the plain TOA model.
    receiver_delays : bool or "auto"
        Estimate a constant delay per receiver (a channel's latency or acoustic centre
        times the speed of sound): TDOA ``M_ij = ||r_i - s_j|| + d_i + o_j`` with receiver
        0 the reference, ``d_0 = 0`` (:mod:`soundgeom.solvers.tdoa.delays`, ``m - 1`` more
        free parameters); TOA ``M_ij = ||r_i - s_j|| + d_i``
        (:class:`soundgeom.solvers.toa.latency.DelayToaModel`, ``m`` more: their common
        part is a latency). The result carries ``receiver_delays_m`` and
        ``receiver_delays_std_m`` (metres). ``"auto"`` (default): as ``latency="auto"``, the
        chosen sub-model is refitted with them (started from its fit) and they are kept
        when every delay is determined (:data:`DELAY_INFLATION`; senders on one side of
        the receivers leave them undetermined) and the criterion says they pay for their
        parameters (recorded in ``metadata["model_choice"]["receiver_delays"]``). Measured
        on every real set: ``docs/real-sets.md``. Not with ``devices`` (device clocks are
        delays) nor ``latency=True``; a fit whose rows are the senders (TOA
        ``toa-senders-...``) keeps the plain model.

    Returns
    -------
    Geometry
        In ``dim`` dimensions (a collinear-receiver fit is padded with zero coordinates:
        receivers on the first axis, each sender known up to a rotation about it).
        ``model`` names the chosen sub-model (one of :data:`MODELS`), ``receiver_dim`` is
        set for lower-dimensional receivers, ``noise_m`` is the fit's noise estimate, and
        ``metadata["model_choice"]`` holds the evidence: the criterion, the noise scale,
        and per candidate its cost, free parameters, residual RMS, inlier count, or why it
        could not be fitted.

    Raises
    ------
    InputError
        Bad arguments, or a matrix that no candidate can take (too few receivers or
        senders, no complete minimal block); the messages of every candidate are joined.
    DegenerateError
        Every candidate that could be tried is degenerate for the data (e.g. receivers
        collinear with ``receiver_dim=2``).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> mics = np.column_stack([rng.uniform(-1, 1, (7, 2)), np.zeros(7)])  # on a table
    >>> spk = rng.uniform(-2, 2, (5, 3))
    >>> D = np.linalg.norm(mics[:, None] - spk[None], axis=2)
    >>> g = calibrate(D, "toa")
    >>> g.model, g.receiver_dim
    ('toa-receivers-planar', 2)
    """
    from . import tdoa, toa

    if model not in ("toa", "tdoa"):
        raise InputError(f"model must be 'toa' or 'tdoa', got {model!r}")
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or not 2 <= dim <= 3:
        raise InputError(f"dim must be 2 or 3, got {dim!r}")
    dim = int(dim)
    if receiver_dim is not None:
        ok = range(1, dim + 1) if model == "toa" else ((2, 3) if dim == 3 else (2,))
        if isinstance(receiver_dim, bool) or receiver_dim not in range(1, dim + 1):
            raise InputError(
                f"receiver_dim must be an integer in [1, {dim}] in {dim}-D "
                f"(1: receivers on a line, 2: in a plane, 3: neither), got {receiver_dim!r}"
            )
        if receiver_dim not in ok:  # TDOA: no solver for collinear receivers
            raise InputError(
                f"there is no TDOA solver for receivers on a line in {dim}-D "
                f"(receiver_dim={receiver_dim}): use receiver_dim="
                f"{' or '.join(map(str, ok))}, or leave it unset"
            )
        receiver_dim = int(receiver_dim)
    if sigma is not None and (not np.isfinite(sigma) or sigma <= 0):
        raise InputError(f"sigma must be a positive number of metres, got {sigma!r}")
    M = np.asarray(M, dtype=float)
    if M.ndim != 2:
        raise InputError(f"the matrix must have shape (m, n), got an array of shape {M.shape}")
    solver: Callable[..., Geometry] = toa.calibrate if model == "toa" else tdoa.calibrate
    kw: dict[str, Any] = dict(sigma=sigma, threshold=threshold, max_iter=max_iter)
    kw.update(confidence=confidence, seed=seed, keep=keep)
    cands = _candidates(model, dim, receiver_dim, *M.shape)
    n_device_params = 0
    if latency not in (True, False, "auto"):
        raise InputError(f"latency must be True, False or 'auto', got {latency!r}")
    auto_latency = latency == "auto"
    if auto_latency and model != "toa":
        auto_latency = False  # TDOA offsets absorb any common delay
    elif latency is True:
        if model != "toa":
            raise InputError(
                "latency is a parameter of the TOA model (TDOA offsets absorb any delay)"
            )
        kw["latency"] = True
        n_device_params = 1
    if receiver_delays not in (True, False, "auto"):
        raise InputError(f"receiver_delays must be True, False or 'auto', got {receiver_delays!r}")
    auto_delays = receiver_delays == "auto" and devices is None and latency is not True
    n_delays = M.shape[0] - (1 if model == "tdoa" else 0)  # TDOA: receiver 0 the reference
    if receiver_delays is True:
        auto_latency = False  # the delays include a latency
        if latency is True:
            raise InputError(
                "receiver_delays and latency are exclusive (the delays include the latency)"
            )
        if devices is not None:
            raise InputError("receiver_delays and devices are exclusive (device clocks are delays)")
        kw["receiver_delays"] = True
        n_device_params = n_delays
    if devices is not None:
        if model != "tdoa":
            raise InputError("devices (asynchronous recorders) need model='tdoa'")
        from .tdoa.devices import calibrate_devices

        solver = calibrate_devices
        kw.update(devices=devices)
        cands = [c for c in cands if c.receiver_dim in (None, dim - 1)]
        for c in cands:
            c.name = c.name.replace("tdoa", "tdoa-async", 1)
            c.drift = bool(drift)
        n_device_params = len(set(np.asarray(devices).tolist())) - 1
    if auto_latency:  # each sub-model without, then with the latency
        cands += [replace(c, latency=True) for c in cands]
    if model == "tdoa" and len(cands) > 1:  # full model first: the gate needs it
        cands = cands[-1:] + cands[:-1]
    if devices is not None and drift is None:  # each sub-model without, then with drift
        for c in cands:
            c.drift = False
        cands += [
            replace(c, name=c.name.replace("tdoa-async", "tdoa-async-drift", 1), drift=True)
            for c in cands
        ]

    obs = np.isfinite(M)
    N = int(obs.sum())
    fits: list[tuple[_Candidate, Geometry, int]] = []
    evidence: list[dict[str, Any]] = []
    errors: list[tuple[_Candidate, SoundgeomError]] = []
    for c in cands:
        lower = c.receiver_dim is not None or c.scene_dim is not None
        if model == "tdoa" and lower and receiver_dim is None:
            full = [g for cc, g, _ in fits if cc.receiver_dim is None]
            if full and _thickness(full[0].receivers) >= TDOA_THIN:
                evidence.append({"model": c.name, "skipped": "the full fit's receivers are "
                                 f"not thin (thickness >= {TDOA_THIN})"})  # fmt: skip
                continue
        if c.latency and any(cc.name == c.name and not cc.latency
                             and isinstance(e, DegenerateError) for cc, e in errors):  # fmt: skip
            # degenerate for the data without the latency: so with it (a latency would
            # only hide the cause, e.g. collinear receivers told coplanar)
            evidence.append({"model": c.name, "latency": True,
                             "skipped": "degenerate without the latency"})  # fmt: skip
            continue
        A = M.T if c.swapped else M
        if c.drift is not None:
            kw["drift"] = c.drift
        if auto_latency:
            kw["latency"] = c.latency
        try:
            g = solver(A, dim=c.fit_dim, receiver_dim=c.receiver_dim, **kw)
        except (InputError, SolveError) as exc:
            if devices is not None and receiver_dim is None and isinstance(exc, InputError):
                # too few entries, sounds or shared sounds for the devices in full
                # dimension: refused (a coplanar fit would hide it), unless asked for
                raise
            log.info("model %s not fitted: %s", c.name, exc)
            errors.append((c, exc))
            evidence.append({"model": c.name, "error": f"{type(exc).__name__}: {exc}"})
            if auto_latency:
                evidence[-1]["latency"] = c.latency
            continue
        if c.scene_dim is not None and model == "toa" and receiver_dim is None:
            off = _off_line(g)
            if off is not None and not off:
                evidence.append({"model": c.name, "skipped": "its receivers lie on a line "
                                 f"within {LINE_K:g} sigma of their fitted positions: the "
                                 "collinear model covers it"})  # fmt: skip
                continue
        rows_p = c.receiver_dim if c.receiver_dim is not None else c.fit_dim
        k = free_parameters(g.receivers, g.senders, g.offsets, c.fit_dim, rows_p)
        k += n_device_params * (2 if c.drift else 1) + int(c.latency)
        fits.append((c, g, k))
    if not fits:
        if len(errors) == 1:
            raise errors[0][1]
        msg = "; ".join(f"{c.name}: {e}" for c, e in errors)
        if any(isinstance(e, SolveError) for _, e in errors):
            raise DegenerateError(f"no {model.upper()} model fits the data ({msg})")
        raise InputError(f"no {model.upper()} model can be fitted ({msg})")

    # one noise scale for every candidate
    res = [g.residuals.T if c.swapped else g.residuals for c, g, _ in fits]
    sig_c = [_sigma(r, g.inliers.T if c.swapped else g.inliers, k, M)
             for r, (c, g, k) in zip(res, fits)]  # fmt: skip
    scale = float(sigma) if sigma is not None else min(sig_c)
    lam = math.log(max(N, 2))

    def score(c: _Candidate, g: Geometry, r: np.ndarray, k: int, s: float) -> dict[str, Any]:
        r = r[obs]
        fin = np.isfinite(r)
        z = np.where(fin, (np.where(fin, r, 0.0) / scale) ** 2, np.inf)
        fit_cost = float(np.minimum(z, TRUNCATION**2).sum())
        return {
            "model": c.name,
            "cost": fit_cost + lam * k,
            "fit_cost": fit_cost,
            "free_parameters": k,
            "sigma_m": s,
            "rms_m": float(np.sqrt(np.mean(r[fin] ** 2))) if fin.any() else math.nan,
            "inliers": int(g.inliers.sum()) if g.inliers is not None else None,
            "unexplained": int((~fin).sum()),
        }

    scored = [score(c, g, r, k, s) for (c, g, k), r, s in zip(fits, res, sig_c)]
    if auto_latency:
        for (c, _, _), e in zip(fits, scored):
            e["latency"] = c.latency
    evidence.extend(scored)
    costs = [e["cost"] for e in scored]
    order = [c.name for c in cands if not c.latency]
    evidence.sort(key=lambda e: (order.index(e["model"]), bool(e.get("latency"))))
    best = int(np.argmin(costs))  # ties: the first, i.e. the simplest
    c, g, k = fits[best]
    # the chosen sub-model again with receiver delays ("auto"), started from its fit (they
    # are small: no new sampling); kept when they are determined and the criterion says
    # they pay (cost with the delays below the cost without)
    choices: dict[str, dict[str, Any]] = {}
    if auto_delays and c.swapped:
        choices["receiver_delays"] = {"estimated": False, "error": "the fit's rows are the senders"}
    elif auto_delays:
        k_d = k - int(c.latency) + n_delays  # the delays replace a kept latency
        kw_d = {key: v for key, v in kw.items() if key != "latency"}
        try:
            ge = solver(M, dim=c.fit_dim, receiver_dim=c.receiver_dim, receiver_delays=True,
                        start=g, **kw_d)  # fmt: skip
        except (InputError, SolveError) as exc:
            log.info("receiver_delays not fitted: %s", exc)
            choices["receiver_delays"] = {"estimated": False,
                                          "error": f"{type(exc).__name__}: {exc}"}  # fmt: skip
        else:
            cost_with = score(c, ge, ge.residuals, k_d, math.nan)["cost"]
            choices["receiver_delays"] = ch = _delay_choice(ge, model, costs[best], cost_with)
            if ch["estimated"]:
                g, k = ge, k_d
    lat_choice: dict[str, Any] | None = None
    if auto_latency:  # the chosen sub-model without and with the latency
        pair = {cc.latency: (i, gg) for i, (cc, gg, _) in enumerate(fits) if cc.name == c.name}
        lat_choice = {"estimated": c.latency}
        if False in pair:
            lat_choice["cost_without"] = costs[pair[False][0]]
        if True in pair:
            gl = pair[True][1]
            lat_choice.update(cost_with=costs[pair[True][0]], latency_m=gl.latency_m,
                              latency_std_m=gl.latency_std_m)  # fmt: skip
        else:
            err = [e for cc, e in errors if cc.name == c.name and cc.latency]
            if err:
                lat_choice["error"] = f"{type(err[0]).__name__}: {err[0]}"
        if choices.get("receiver_delays", {}).get("estimated") and c.latency:
            lat_choice.update(estimated=False, replaced_by="receiver_delays")
        choices["latency"] = lat_choice
    if covariances and g.inliers is not None:
        _try_covariances(g, model, float(g.metadata.get("sigma_m", scale)))
    if c.swapped:
        g = _swap(g)
    if g.dim < dim:
        g = g.padded(dim)
    if c.scene_dim is not None:  # the receivers lie in the scene's plane (z = 0)
        g.receiver_dim = c.scene_dim
        g.metadata["scene_dim"] = c.scene_dim
    if c.receiver_dim == 1 and dim == 3:
        _rotation_flags(g)
    g.model = c.name
    if g.noise_m is None and g.metadata.get("sigma_m") is not None:
        g.noise_m = float(g.metadata["sigma_m"])
    g.metadata["model_choice"] = {
        "chosen": c.name,
        "forced": receiver_dim is not None,
        "criterion": f"sum min((r/sigma)^2, {TRUNCATION:g}^2) + log(N) * free_parameters",
        "sigma_m": scale,
        "sigma_given": sigma is not None,
        "entries": N,
        "candidates": evidence,
    }
    g.metadata["model_choice"].update(choices)
    return g


def _delay_choice(ge: Geometry, model: str, cost_without: float, cost_with: float) -> dict:
    """The evidence of a refit with receiver delays (``metadata["model_choice"]
    ["receiver_delays"]``): kept (``estimated``) when the criterion says they pay and every
    delay is determined (:data:`DELAY_INFLATION`) and small (:data:`DELAY_MAX_FRACTION`)."""
    keep_it = cost_with < cost_without
    infl = _delay_inflation(ge, model)
    ch: dict[str, Any] = {"cost_without": cost_without, "cost_with": cost_with}
    ch.update(inflation=infl, determined=infl <= DELAY_INFLATION)
    R = ge.receivers[np.isfinite(ge.receivers).all(axis=1)]
    spread = float(np.sqrt(np.mean(np.sum((R - R.mean(axis=0)) ** 2, axis=1))))
    big = float(np.nanmax(np.abs(ge.receiver_delays_m)))
    if not infl <= DELAY_INFLATION:
        keep_it = False
        ch["reason"] = (
            f"delays undetermined: a delay's 1-sigma is {infl:.3g} times that of a "
            f"row mean (> {DELAY_INFLATION:g}; senders on one side of a receiver "
            "trade its delay against a move towards them)"
        )
    elif not big <= DELAY_MAX_FRACTION * spread:
        keep_it = False
        ch["reason"] = (
            f"delays of up to {big:.3g} m against a receiver spread of {spread:.3g} m "
            f"(> {DELAY_MAX_FRACTION:g}): model error, not channel delays"
        )
    ch["estimated"] = bool(keep_it)
    ch.update(
        receiver_delays_m=ge.receiver_delays_m.tolist(),
        receiver_delays_std_m=ge.receiver_delays_std_m.tolist(),
    )
    return ch


def _delay_inflation(g: Geometry, model: str) -> float:
    """Largest ratio of a receiver delay's 1-sigma to ``noise / sqrt(n_i)`` (inf: a delay
    without a finite 1-sigma); TDOA's reference receiver (delay 0 by the gauge) is left out."""
    sd = np.asarray(g.receiver_delays_std_m, float)
    n_i = g.inliers.sum(axis=1) if g.inliers is not None else np.isfinite(g.residuals).sum(1)
    start = 1 if model == "tdoa" else 0
    sd, n_i = sd[start:], n_i[start:]
    if not sd.size or not np.isfinite(sd).all() or not g.noise_m or (n_i == 0).any():
        return math.inf
    return float(np.max(sd * np.sqrt(n_i) / float(g.noise_m)))


def _off_line(g: Geometry) -> bool | None:
    """Whether some placed receiver of a 2-D fit is off the receivers' best-fit line by more
    than ``LINE_K`` of its 1-sigma across it (None: no covariances to tell)."""
    ok = np.isfinite(g.receivers).all(axis=1)
    if g.receiver_cov is None or ok.sum() < 3:
        return None
    X = g.receivers[ok, :2]
    c0 = X.mean(axis=0)
    normal = np.linalg.svd(X - c0)[2][-1]
    dev = np.abs((X - c0) @ normal)
    cov = g.receiver_cov[ok][:, :2, :2]
    sd = np.sqrt(np.maximum(np.einsum("i,kij,j->k", normal, cov, normal), 0.0))
    good = np.isfinite(sd)
    if not good.any():
        return None
    return bool((dev[good] > LINE_K * sd[good]).any())


def _rotation_flags(g: Geometry) -> None:
    """Flag every placed sender of a collinear-receiver fit as known up to a rotation."""
    flags = list(g.sender_flags) if g.sender_flags else [""] * g.n
    for j in np.flatnonzero(np.isfinite(g.senders).all(axis=1)):
        flags[j] = ROTATION_FLAG + (f"; {flags[j]}" if flags[j] else "")
    g.sender_flags = flags
    g.metadata["rotation_undetermined"] = (
        "receivers on a line: every sender is known up to a rotation about it (the result "
        "has the receivers on the x axis and each sender at its distance from it in the "
        "x-y plane, y >= 0)"
    )


def _try_covariances(g: Geometry, model: str, noise: float) -> None:
    try:
        _covariances(g, model, noise)
    except SoundgeomError as exc:  # e.g. a gauge the placed nodes cannot fix
        g.metadata["covariance_note"] = f"no covariances: {exc}"
