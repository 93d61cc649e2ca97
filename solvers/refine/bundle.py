"""Bundle adjustment: maximum-likelihood TOA / TDOA geometry with covariances.

``bundle_adjust`` minimizes ``sum_ij rho((model_ij - M_ij) / f_scale)`` over all receiver and
sender positions (and TDOA offsets) with :func:`scipy.optimize.least_squares` (method
``trf``), an analytic Jacobian and its sparsity pattern, or (``method="schur"``) with the
Schur-complement Levenberg–Marquardt of :mod:`solvers.refine.schur`, which reaches the same
optimum faster on small problems and is what the robust calibrations use. With
``loss="linear"`` and i.i.d. Gaussian noise this is the maximum-likelihood estimate.

Gauge
-----
The gauge (translation, rotation) is **fixed by reparametrization** during the
optimization, so the problem is well posed: ``k = pr`` well-spread receivers carry
``k(k+1)/2`` constraints (one is held fixed, the next moves only along the line to the
first, the next only in their plane, ...; see :mod:`solvers.refine.gauge`). The mirror is a
discrete ambiguity and stays whatever the initial geometry chose. The *reported
covariances* are in the gauge of the pseudo-inverse: they describe the error left after
the best rigid alignment of all points. When the user holds nodes fixed with ``fixed``,
those nodes define the frame instead: no gauge constraints are added and covariances are
relative to the fixed nodes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..._threads import single_thread
from .._input import check_matrix
from ..errors import DegenerateError, InputError
from ..geometry import Geometry
from .crlb import covariance
from .gauge import Layout, gauge_basis
from .model import evaluate, evaluate_devices, jacobian, sparsity
from .schur import rho1, robust_cost, schur_lm

__all__ = ["LOSSES", "Refinement", "bundle_adjust"]

#: Robust losses and their tuning constant c: ``f_scale = c * sigma`` (95 % asymptotic
#: efficiency at Gaussian noise for huber and cauchy; soft_l1 uses huber's transition).
ROBUST_C = {"huber": 1.345, "soft_l1": 1.345, "cauchy": 2.385}
LOSSES = ("linear", *ROBUST_C)
#: Measurement models of :func:`bundle_adjust`.
MODELS = ("toa", "tdoa", "tdoa-async")
#: Optimizers of :func:`bundle_adjust` (see its ``method``).
METHODS = ("trf", "schur")
#: ``method="schur"``: stop when the relative cost decrease of a step falls below it.
SCHUR_TOL = 1e-12
#: With a robust loss, entries with ``|residual| > INLIER_K * sigma`` are outliers.
INLIER_K = 3.0
#: Problems up to this many free parameters use a dense Jacobian and the exact TR solver.
DENSE_PARAMS = 1000
DENSE_ENTRIES = 4_000_000
#: Extra least_squares options of the sparse (lsmr) path: Jacobian column scaling makes
#: the inexact lsmr steps converge in ~10 iterations instead of ~100.
SPARSE_OPTS: dict[str, Any] = {"x_scale": "jac"}
#: Block-Jacobi preconditioning of the sender blocks on the sparse path.
PRECONDITION = True
#: Evaluation budget of one least-squares pass.
MAX_NFEV = 200
#: Robust passes with re-estimated scale (sigma unknown) and inlier polishing passes.
MAX_SCALE_PASSES = 4
#: Sparse path: IRLS re-weightings per robust pass and evaluations per re-weighting.
IRLS_MAX = 20
IRLS_NFEV = 10
IRLS_RTOL = 1e-6
MAX_POLISH = 8


@dataclass
class Refinement:
    """Result of :func:`bundle_adjust`.

    Attributes
    ----------
    geometry : Geometry
        The refined geometry, with ``residuals``, ``inliers``, ``receiver_cov``,
        ``sender_cov`` and (TDOA) ``offset_std`` filled in. With ``receiver_dim=p`` it is
        expressed in a frame where the receivers' last coordinate is zero (the initial
        frame when the initial geometry already had that form).
    residuals : ndarray, shape (m, n)
        Measured minus modelled value, metres (NaN where missing).
    inliers : ndarray of bool, shape (m, n)
        Entries treated as inliers: every observed entry with ``loss="linear"``, else those
        with ``|residual| <= INLIER_K * sigma``.
    cost_before, cost_after : float
        ``0.5 * sum rho`` at the initial and the refined geometry (the loss of the final
        pass, same scale), m^2.
    iterations : int
        Jacobian evaluations (trust-region iterations; ``method="schur"``: accepted
        Levenberg–Marquardt steps), all passes.
    nfev : int
        Function evaluations, all passes.
    status : int
        :func:`scipy.optimize.least_squares` status of the final pass (> 0: converged;
        ``method="schur"``: :class:`solvers.refine.schur.LMResult` status, same sign rule).
    message : str
        Its stopping reason.
    sigma : float
        Noise level used for the covariances and the robust scale, metres.
    sigma_estimated : bool
        True when ``sigma`` was estimated from the residuals.
    covariance : ndarray, shape (P, P) or None
        Full covariance of the packed parameters for small problems (see
        :mod:`solvers.refine.gauge` for the layout), m^2.
    layout : Layout
        Layout of the packed parameter vector.
    """

    geometry: Geometry
    residuals: np.ndarray
    inliers: np.ndarray
    cost_before: float
    cost_after: float
    iterations: int
    nfev: int
    status: int
    message: str
    sigma: float
    sigma_estimated: bool
    covariance: np.ndarray | None = None
    layout: Layout | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """True when the optimizer reported convergence."""
        return self.status > 0


def _index_set(name: str, v: Any, size: int) -> np.ndarray:
    a = np.asarray(v)
    if a.dtype == bool:
        if a.shape != (size,):
            raise InputError(f"fixed[{name!r}] as a mask must have shape ({size},)")
        return a
    a = a.astype(int).reshape(-1)
    if a.size and (a.min() < -size or a.max() >= size):
        raise InputError(f"fixed[{name!r}] has an index out of range for {size} {name}")
    out = np.zeros(size, dtype=bool)
    out[a] = True
    return out


def _parse_fixed(
    fixed: Mapping[str, Iterable[int] | np.ndarray] | None, layout: Layout
) -> tuple[np.ndarray, bool]:
    free = np.ones(layout.size, dtype=bool)
    if not fixed:
        return free, False
    if not isinstance(fixed, Mapping):
        raise InputError(
            "fixed must be a dict with keys 'receivers', 'senders' and/or 'offsets' "
            "(index lists or boolean masks)"
        )
    unknown = set(fixed) - {"receivers", "senders", "offsets"}
    if unknown:
        raise InputError(f"unknown keys in fixed: {sorted(unknown)}")
    anchored = False
    if "receivers" in fixed:
        fr = _index_set("receivers", fixed["receivers"], layout.m)
        free[layout.receiver_index(np.flatnonzero(fr)).ravel()] = False
        anchored |= bool(fr.any())
    if "senders" in fixed:
        fsd = _index_set("senders", fixed["senders"], layout.n)
        free[layout.sender_index(np.flatnonzero(fsd))[:, : layout.d].ravel()] = False
        anchored |= bool(fsd.any())
    if "offsets" in fixed:
        if not layout.tdoa:
            raise InputError("fixed['offsets'] needs model='tdoa'")
        fo = _index_set("offsets", fixed["offsets"], layout.n)
        free[layout.sender_index(np.flatnonzero(fo))[:, layout.d]] = False
    return free, anchored


def _plane_frame(g: Geometry, p: int) -> tuple[Geometry, np.ndarray, np.ndarray]:
    """Express ``g`` in a frame whose first ``p`` axes span the receivers' plane."""
    d = g.dim
    scale = max(float(np.abs(g.points).max()), 1e-300)
    if g.receiver_dim == p and np.abs(g.receivers[:, p:]).max() <= 1e-9 * scale:
        out = g.copy()
        out.receivers[:, p:] = 0.0
        return out, np.eye(d), np.zeros(d)
    c = g.receivers.mean(0)
    _, _, Vt = np.linalg.svd(g.receivers - c)
    if np.linalg.det(Vt) < 0:
        Vt[-1] *= -1
    out = g.transformed(Vt, -Vt @ c)
    out.receivers[:, p:] = 0.0
    return out, Vt, -Vt @ c


def bundle_adjust(
    M: np.ndarray,
    init: Geometry,
    *,
    model: str,
    receiver_dim: int | None = None,
    loss: str = "linear",
    sigma: float | None = None,
    fixed: Mapping[str, Iterable[int] | np.ndarray] | None = None,
    method: str = "schur",
    polish: bool = True,
    devices: np.ndarray | None = None,
    drift: bool = False,
) -> Refinement:
    """Refine a TOA or TDOA geometry to the (robust) maximum-likelihood estimate.

    Parameters
    ----------
    M : ndarray, shape (m, n)
        Measurements in metres, rows = receivers, columns = senders, NaN where missing:
        distances ``||r_i - s_j||`` (``model="toa"``) or ``||r_i - s_j|| + o_j``
        (``model="tdoa"``).
    init : Geometry
        Starting geometry: receivers (m, d), senders (n, d) and, for TDOA, offsets (n,)
        (absent or NaN offsets are initialized to the median of ``M - distances`` per
        sender). Nodes whose initial position has a NaN (e.g. senders a solver could not
        place) are left out together with their measurements and come back as NaN, with
        NaN covariances and ``inliers`` False; ``Refinement.covariance`` and ``layout``
        then refer to the kept nodes (``info["kept_receivers"]``, ``["kept_senders"]``).
    model : {"toa", "tdoa", "tdoa-async"}
        ``"tdoa-async"``: receivers on asynchronous devices,
        ``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` with ``d`` the device of
        receiver ``i``, a start offset ``u_d`` (metres) and a clock drift ``eps_d``
        (dimensionless) per device; device 0 is the time reference (``u_0 = eps_0 = 0``).
        Starting values from ``init.device_offsets`` / ``init.device_drift`` (zeros when
        absent). The result carries ``device_offsets``, ``device_drift`` and their
        1-sigma ``device_offset_std`` / ``device_drift_std`` (``info["device_cov"]``: their
        joint covariance, offsets then drifts, reference left out).
    receiver_dim : int, optional
        ``p = d - 1``: the receivers are kept in a ``p``-dimensional affine subspace (table
        case: microphones coplanar, senders free in ``p + 1``); they are parametrized by
        ``p`` coordinates in that plane. ``p = d`` (or None) leaves them free.
    loss : {"linear", "huber", "soft_l1", "cauchy"}
        Loss of :func:`scipy.optimize.least_squares`. A robust loss uses
        ``f_scale = ROBUST_C[loss] * sigma``; its estimate then classifies every entry
        (inlier when ``|residual| <= INLIER_K * max(sigma, robust spread)``) and is
        polished by the maximum-likelihood fit (linear loss) to the inliers,
        re-classifying until the inlier set is stable. The polish removes the bias that
        the bounded but non-zero influence of gross outliers leaves in a Huber-type
        estimate. On the sparse path (large problems) the robust passes are computed by
        iteratively reweighted least squares with the same loss's weights. ``cauchy``
        (redescending) is the most reliable choice when senders are weakly determined
        (TDOA far field, few receivers per sender): there the constant influence of
        gross outliers under ``huber`` / ``soft_l1`` can drag a sender along its weak
        direction beyond what the polish can repair.
    sigma : float, optional
        Measurement standard deviation in metres. When omitted it is estimated from the
        residuals (robust losses: 1.4826 MAD of the initial residuals for a first pass,
        then of the first-pass residuals for a second pass; covariances use
        ``sqrt(sum r^2 / (K - P))`` over the inliers).
    fixed : dict, optional
        Parameters to hold at their initial values: ``{"receivers": idx, "senders": idx,
        "offsets": idx}``, each an index list or a boolean mask. Fixing any receiver or
        sender makes those nodes define the frame (no automatic gauge constraints;
        covariances relative to them); ``"offsets"`` alone keeps the automatic gauge.
    method : {"schur", "trf"}
        ``"trf"``: :func:`scipy.optimize.least_squares` as described above.
        ``"schur"`` (default): the Levenberg–Marquardt with the Schur complement on the
        senders of
        :mod:`solvers.refine.schur` (robust losses by re-weighting, gauge left free under
        the damping, same passes, covariances and result). It reaches the same optimum
        3–10 times faster on small and medium problems (each dense ``"trf"`` iteration is
        an SVD of the whole Jacobian; measured 10 x 30 synthetic 3x, the 12 x 89 chirp
        data 10x; see ``docs/refine.md``) and, with its per-sender sweeps and Newton
        steps, grows linearly with the senders (issue 15). The robust calibrations use it.
    polish : bool
        With a robust loss, finish with the maximum-likelihood fit to the inliers (default).
        ``False`` returns the robust (M-) estimate itself, inliers classified once. On data
        whose errors are not Gaussian (real recordings: reflections, systematic timing
        errors) the robust estimate can be the better one: on the chirp data set data1 the
        Huber estimate has 3.7–3.8 cm microphone error, the polished one 5.1–5.8 cm.

    Returns
    -------
    Refinement

    Raises
    ------
    InputError
        Bad shapes, infinite values or entries beyond 1e12 m in ``M``, non-finite initial
        values, unknown model, loss or method, bad ``fixed``.
    DegenerateError
        A node without enough measurements, or receivers too degenerate to fix the gauge.

    Examples
    --------
    >>> import numpy as np
    >>> from soundgeom.solvers import Geometry
    >>> rng = np.random.default_rng(0)
    >>> truth = Geometry(rng.uniform(-1, 1, (6, 3)), rng.uniform(-2, 2, (10, 3)))
    >>> D = truth.distances() + 1e-3 * rng.normal(size=(6, 10))
    >>> start = Geometry(truth.receivers + 0.05, truth.senders - 0.05)
    >>> ref = bundle_adjust(D, start, model="toa")
    >>> ref.success, bool(np.abs(ref.residuals).max() < 5e-3)
    (True, True)
    """
    M = check_matrix(M, "bundle_adjust", name="M", missing=True)
    kw = {"model": model, "receiver_dim": receiver_dim, "loss": loss, "sigma": sigma}
    kw.update(method=method, polish=polish, devices=devices, drift=drift)
    with single_thread():
        if not isinstance(init, Geometry):
            raise InputError("init must be a solvers.Geometry")
        good_r = np.isfinite(init.receivers).all(1)
        good_s = np.isfinite(init.senders).all(1)
        if good_r.all() and good_s.all():
            return _bundle_adjust(M, init, fixed=fixed, **kw)
        return _without_unplaced(M, init, good_r, good_s, fixed, kw)


def _without_unplaced(
    M: np.ndarray,
    init: Geometry,
    good_r: np.ndarray,
    good_s: np.ndarray,
    fixed: Mapping[str, Iterable[int] | np.ndarray] | None,
    kw: dict[str, Any],
) -> Refinement:
    """Refine the nodes with finite initial positions; the others come back as NaN."""
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape != (init.m, init.n):
        raise InputError(
            f"M must have shape (m, n) = ({init.m}, {init.n}) to match init, got {M.shape}"
        )
    if not good_r.any() or not good_s.any():
        raise InputError("init has no receiver or no sender with a finite position")
    sub_fixed = None
    if fixed:
        if not isinstance(fixed, Mapping):
            raise InputError("fixed must be a dict with keys 'receivers', 'senders', 'offsets'")
        sizes = {"receivers": (init.m, good_r), "senders": (init.n, good_s)}
        sizes["offsets"] = sizes["senders"]
        sub_fixed = {}
        for key, v in fixed.items():
            if key not in sizes:
                raise InputError(f"unknown keys in fixed: {[key]}")
            size, good = sizes[key]
            sub_fixed[key] = _index_set(key, v, size)[good]
    names_r = None if init.receiver_names is None else list(np.array(init.receiver_names)[good_r])
    names_s = None if init.sender_names is None else list(np.array(init.sender_names)[good_s])
    if kw.get("devices") is not None:
        kw = dict(kw, devices=np.asarray(kw["devices"], dtype=int)[good_r])
    sub = Geometry(
        init.receivers[good_r],
        init.senders[good_s],
        offsets=None if init.offsets is None else init.offsets[good_s],
        receiver_dim=init.receiver_dim,
        receiver_names=names_r,
        sender_names=names_s,
        receiver_devices=None if init.receiver_devices is None else init.receiver_devices[good_r],
        device_names=init.device_names,
        device_offsets=init.device_offsets,
        device_drift=init.device_drift,
        metadata=init.metadata,
    )
    r = _bundle_adjust(M[np.ix_(good_r, good_s)], sub, fixed=sub_fixed, **kw)
    g = r.geometry
    m, n = init.m, init.n

    def spread(a: np.ndarray | None, good: np.ndarray, size: int, fill: Any = np.nan) -> Any:
        if a is None:
            return None
        out = np.full((size, *a.shape[1:]), fill, dtype=a.dtype)
        out[good] = a
        return out

    residuals = np.full((m, n), np.nan)
    residuals[np.ix_(good_r, good_s)] = r.residuals
    inliers = np.zeros((m, n), dtype=bool)
    inliers[np.ix_(good_r, good_s)] = r.inliers
    meta = dict(g.metadata)
    meta["refine"] = dict(meta["refine"])
    meta["refine"]["unplaced_receivers"] = np.flatnonzero(~good_r).tolist()
    meta["refine"]["unplaced_senders"] = np.flatnonzero(~good_s).tolist()
    geom = Geometry(
        receivers=spread(g.receivers, good_r, m),
        senders=spread(g.senders, good_s, n),
        offsets=spread(g.offsets, good_s, n),
        receiver_dim=g.receiver_dim,
        residuals=residuals,
        inliers=inliers,
        receiver_cov=spread(g.receiver_cov, good_r, m),
        sender_cov=spread(g.sender_cov, good_s, n),
        offset_std=spread(g.offset_std, good_s, n),
        receiver_names=init.receiver_names,
        sender_names=init.sender_names,
        receiver_devices=None
        if g.receiver_devices is None
        else spread(g.receiver_devices, good_r, m, 0),
        device_names=g.device_names,
        device_offsets=g.device_offsets,
        device_drift=g.device_drift,
        device_offset_std=g.device_offset_std,
        device_drift_std=g.device_drift_std,
        metadata=meta,
    )
    info = dict(r.info)
    info.update(kept_receivers=np.flatnonzero(good_r), kept_senders=np.flatnonzero(good_s))
    return Refinement(
        geometry=geom,
        residuals=residuals,
        inliers=inliers,
        cost_before=r.cost_before,
        cost_after=r.cost_after,
        iterations=r.iterations,
        nfev=r.nfev,
        status=r.status,
        message=r.message,
        sigma=r.sigma,
        sigma_estimated=r.sigma_estimated,
        covariance=r.covariance,
        layout=r.layout,
        info=info,
    )


def _bundle_adjust(
    M: np.ndarray,
    init: Geometry,
    *,
    model: str,
    receiver_dim: int | None = None,
    loss: str = "linear",
    sigma: float | None = None,
    fixed: Mapping[str, Iterable[int] | np.ndarray] | None = None,
    method: str = "schur",
    polish: bool = True,
    devices: np.ndarray | None = None,
    drift: bool = False,
) -> Refinement:
    if model not in MODELS:
        raise InputError(f"model must be one of {MODELS}, got {model!r}")
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {LOSSES}, got {loss!r}")
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    if not isinstance(init, Geometry):
        raise InputError("init must be a solvers.Geometry")
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape != (init.m, init.n):
        raise InputError(
            f"M must have shape (m, n) = ({init.m}, {init.n}) to match init, got {M.shape}"
        )
    if not (np.isfinite(init.receivers).all() and np.isfinite(init.senders).all()):
        raise InputError("init has non-finite positions")
    if sigma is not None and (not np.isfinite(sigma) or sigma <= 0):
        raise InputError(f"sigma must be a positive number of metres, got {sigma!r}")
    d = init.dim
    pr = d
    frame_R, frame_t = np.eye(d), np.zeros(d)
    g0 = init.copy()
    if receiver_dim is not None:
        p = int(receiver_dim)
        if p < 1 or p > d:
            raise InputError(f"receiver_dim must lie in [1, {d}], got {receiver_dim}")
        if p == d - 1:
            pr = p
            g0, frame_R, frame_t = _plane_frame(init, p)
        elif p < d:
            raise InputError(
                f"receiver_dim={p} needs senders in {p + 1}-D, but init is {d}-D: "
                f"express the geometry in {p + 1} coordinates"
            )
    tdoa = model != "toa"
    if model == "tdoa-async":
        dev, u0, e0 = _device_start(init, devices)
        layout = Layout(init.m, init.n, d, pr, True, tuple(dev.tolist()), bool(drift), len(u0))
        Mc = (M - u0[dev][:, None]) / (1 + e0[dev])[:, None]
    else:
        if devices is not None:
            raise InputError("devices need model='tdoa-async'")
        layout = Layout(init.m, init.n, d, pr, tdoa)
        u0 = e0 = None
        Mc = M
    obs = np.isfinite(M)
    J, I = np.nonzero(obs.T)  # sender-major order: sequential memory access in the Jacobian
    z = M[I, J]
    _check_counts(obs, layout)
    if tdoa:
        with np.errstate(all="ignore"):
            off = np.nanmedian(Mc - g0.distances(), axis=0)
        if g0.offsets is not None:
            known = np.isfinite(g0.offsets)
            off[known] = g0.offsets[known]
    else:
        off = None
    x0 = layout.pack(g0.receivers, g0.senders, off, u0, e0)
    free, anchored = _parse_fixed(fixed, layout)
    schur = method == "schur"
    if schur:  # x = x0 + theta; fixed parameters by the mask, gauge free (damped)
        if not free.any():
            raise InputError("everything is fixed: nothing to refine")
        T = sp.identity(layout.size, format="csr")
        gauge_nodes: list[int] = []
        k = layout.pr
        npar = int(free.sum()) - (0 if anchored else k * (k + 1) // 2)
    else:
        T, gauge_nodes = gauge_basis(x0, layout, free, fix_gauge=not anchored)
        npar = T.shape[1]
    nth = T.shape[1]
    if nth == 0:
        raise InputError("everything is fixed: nothing to refine")
    dense = schur or (nth <= DENSE_PARAMS and len(I) * nth <= DENSE_ENTRIES)
    if not dense and PRECONDITION and not layout.nq and free[layout.nr :].all():
        T = T @ _sender_preconditioner(x0, layout, I, J, nth)
    Tcsc = T.tocsc()

    def xof(th: np.ndarray) -> np.ndarray:
        return x0 + T @ th

    def make(rows: np.ndarray) -> tuple[Any, Any, dict[str, Any]]:
        Ir, Jr, zr = I[rows], J[rows], z[rows]

        def fun(th: np.ndarray) -> np.ndarray:
            v, _, _ = evaluate(xof(th), layout, Ir, Jr)
            return v - zr

        def jac(th: np.ndarray) -> Any:
            xx = xof(th)
            _, gr, gs = evaluate(xx, layout, Ir, Jr)
            gg = evaluate_devices(xx, layout, Ir, Jr)
            Jt = jacobian(layout, Ir, Jr, gr, gs, grad_g=gg) @ Tcsc
            return Jt.toarray() if dense else Jt.tocsr()

        opts: dict[str, Any] = {"method": "trf", "x_scale": 1.0, "max_nfev": MAX_NFEV}
        if dense:
            opts.update(tr_solver="exact", ftol=1e-12, xtol=1e-12, gtol=1e-12)
        else:
            pattern = (sparsity(layout, Ir, Jr) @ Tcsc).tocsr()
            pattern.data[:] = 1.0
            opts.update(tr_solver="lsmr", jac_sparsity=pattern, ftol=1e-10, xtol=1e-10, gtol=1e-10)
            opts.update(SPARSE_OPTS)
        return fun, jac, opts

    everything = np.ones(len(z), dtype=bool)
    if schur:

        def fun_all(th: np.ndarray) -> np.ndarray:
            return evaluate(xof(th), layout, I, J)[0] - z

        jac_all, opts_all = None, {}
    else:
        fun_all, jac_all, opts_all = make(everything)
    f0 = fun_all(np.zeros(nth))
    scale_ref = max(float(np.median(np.abs(z))), 1e-300) if z.size else 1.0
    floor = 1e-12 * scale_ref

    def mad(f: np.ndarray) -> float:
        # 1.4826 MAD, corrected for the degrees of freedom the fit absorbs
        dof = np.sqrt(len(f) / max(len(f) - npar, 1)) if len(f) > npar else 1.0
        return max(1.4826 * float(np.median(np.abs(f))) * dof, floor)

    th = np.zeros(nth)
    iterations = nfev = 0
    passes: list[dict[str, Any]] = []
    res = None

    def run(fun: Any, jac: Any, opts: dict[str, Any], lo: str, fs: float, kind: str) -> None:
        nonlocal th, iterations, nfev, res
        res = least_squares(fun, th, jac, loss=lo, f_scale=fs, **opts)
        th = res.x
        iterations += int(res.njev or 0)
        nfev += int(res.nfev)
        passes.append(
            {"kind": kind, "f_scale": fs, "status": int(res.status), "cost": float(res.cost)}
        )

    def run_schur(rows: np.ndarray, lo: str, fs: float, kind: str) -> None:
        nonlocal th, iterations, nfev, res
        res = schur_lm(
            xof(th),
            layout,
            I[rows],
            J[rows],
            z[rows],
            loss=lo,
            f_scale=fs,
            free=free,
            max_iter=MAX_NFEV,
            tol=SCHUR_TOL,
        )
        th = res.x - x0
        iterations += res.iterations
        nfev += res.nfev
        passes.append({"kind": kind, "f_scale": fs, "status": res.status, "cost": res.cost})

    def irls(fs: float) -> None:
        # sparse path: iteratively reweighted least squares with the loss's weights
        # rho'((f / fs)^2); scipy's robust-loss scaling with inexact lsmr steps does not
        # converge within hundreds of evaluations on these problems
        nonlocal th
        prev = None
        for _ in range(IRLS_MAX):
            sw = np.sqrt(rho1((fun_all(th) / fs) ** 2, loss))

            def fun_w(t: np.ndarray, sw: np.ndarray = sw) -> np.ndarray:
                return fun_all(t) * sw

            def jac_w(t: np.ndarray, sw: np.ndarray = sw) -> Any:
                return sp.diags(sw) @ jac_all(t)

            o = dict(opts_all, max_nfev=IRLS_NFEV)
            run(fun_w, jac_w, o, "linear", fs, f"{loss} (IRLS)")
            cost = robust_cost(fun_all(th), loss, fs)
            if prev is not None and abs(prev - cost) <= IRLS_RTOL * max(prev, 1e-300):
                break
            prev = cost

    if loss == "linear":
        f_scale = 1.0
        if schur:
            run_schur(everything, "linear", 1.0, "linear")
        else:
            run(fun_all, jac_all, opts_all, "linear", 1.0, "linear")
        inl = everything.copy()
    else:
        # robust passes: with sigma given, one pass at f_scale = c * sigma; otherwise the
        # scale starts at the (MAD) spread of the starting residuals and is re-estimated
        # after every pass until stable. On the sparse path the robust passes only need to
        # get the classification right (the polish below gives the estimate); they use IRLS.
        s_cur = float(sigma) if sigma is not None else mad(f0)
        for _ in range(MAX_SCALE_PASSES):
            f_scale = ROBUST_C[loss] * s_cur
            if schur:
                run_schur(everything, loss, f_scale, loss)
            elif dense:
                run(fun_all, jac_all, opts_all, loss, f_scale, loss)
            else:
                irls(f_scale)
            if sigma is not None:
                break
            s_new = mad(fun_all(th))
            done = abs(s_new - s_cur) <= 0.3 * s_cur
            s_cur = s_new
            if done:
                break
        # classify, then polish: maximum likelihood (linear loss) on the inliers only,
        # re-classifying until the inlier set is stable. The threshold is INLIER_K times
        # the larger of sigma (when given) and the robust (MAD) spread of the current
        # residuals, so an imperfect robust estimate is trimmed gradually instead of
        # discarding good entries of the nodes it has not yet fitted.
        s_min = float(sigma) if sigma is not None else 0.0
        f_all = fun_all(th)
        s_cur = max(s_min, mad(f_all))
        inl = np.abs(f_all) <= INLIER_K * s_cur
        for _ in range(MAX_POLISH if polish else 0):
            if inl.sum() == 0:
                break
            if schur:
                run_schur(inl, "linear", 1.0, "inlier polish")
            else:
                fun_in, jac_in, opts_in = make(inl)
                run(fun_in, jac_in, opts_in, "linear", 1.0, "inlier polish")
            f_all = fun_all(th)
            s_cur = max(s_min, mad(f_all[inl]))
            new = np.abs(f_all) <= INLIER_K * s_cur
            if np.array_equal(new, inl):
                break
            inl = new
    f = fun_all(th)
    x = xof(th)
    sig_est = float(np.sqrt(np.sum(f[inl] ** 2) / max(int(inl.sum()) - npar, 1)))
    sig_used = float(sigma) if sigma is not None else sig_est
    cov = covariance(
        x,
        layout,
        I,
        J,
        inl.astype(float),
        free,
        sigma=sig_used,
        fix_gauge=not anchored,
    )
    R, S, o = layout.unpack(x)
    dev_fields: dict[str, Any] = {}
    if layout.devices:
        du, de = layout.unpack_devices(x)
        k = layout.ndev
        ustd, estd = np.zeros(k), np.zeros(k)
        dc = cov["device_cov"]
        sd = np.sqrt(np.maximum(np.diag(dc), 0.0))
        ustd[1:] = sd[: k - 1]
        if layout.drift:
            estd[1:] = sd[k - 1 :]
        dev_fields = {
            "receiver_devices": layout.device_array,
            "device_names": init.device_names,
            "device_offsets": du,
            "device_drift": de,
            "device_offset_std": ustd,
            "device_drift_std": estd,
        }
    residuals = np.full(M.shape, np.nan)
    residuals[I, J] = -f
    inliers = np.zeros(M.shape, dtype=bool)
    inliers[I, J] = inl
    meta = dict(g0.metadata)
    meta["refine"] = {
        "model": model,
        "loss": loss,
        "f_scale": f_scale,
        "sigma": sig_used,
        "sigma_estimated": sigma is None,
        "status": int(res.status),
        "message": str(res.message),
        "iterations": iterations,
        "method": method,
        "polish": polish,
        "jacobian": "schur" if schur else ("dense" if dense else "sparse"),
        "gauge": "fixed nodes" if anchored else f"receivers {gauge_nodes}",
        "frame_rotation": frame_R.tolist(),
        "frame_translation": frame_t.tolist(),
        "passes": passes,
    }
    geom = Geometry(
        receivers=R,
        senders=S,
        offsets=o,
        receiver_dim=pr if pr < d else (init.receiver_dim if receiver_dim is None else None),
        residuals=residuals,
        inliers=inliers,
        receiver_cov=cov["receiver_cov"],
        sender_cov=cov["sender_cov"],
        offset_std=cov["offset_std"],
        receiver_names=init.receiver_names,
        sender_names=init.sender_names,
        metadata=meta,
        **dev_fields,
    )
    if geom.receiver_dim is not None and geom.receiver_dim < d and pr == d:
        geom.receiver_dim = None  # free receivers no longer satisfy the subspace tag
    return Refinement(
        geometry=geom,
        residuals=residuals,
        inliers=inliers,
        cost_before=robust_cost(f0, loss, f_scale),
        cost_after=robust_cost(f, loss, f_scale),
        iterations=iterations,
        nfev=nfev,
        status=int(res.status),
        message=str(res.message),
        sigma=sig_used,
        sigma_estimated=sigma is None,
        covariance=cov["full"],
        layout=layout,
        info={
            "passes": passes,
            "position_trace": cov["position_trace"],
            "device_cov": cov["device_cov"],
        },
    )


def _sender_preconditioner(
    x0: np.ndarray, layout: Layout, I: np.ndarray, J: np.ndarray, nth: int
) -> sp.csr_matrix:
    """Block-Jacobi change of variables for the sender blocks (sparse path).

    Each sender's parameters (position, offset) are replaced by ``B_j^-1`` times them with
    ``B_j^T H_j B_j = I`` for its Gauss–Newton block ``H_j`` at the start, which removes the
    strong position/offset coupling that slows the inner lsmr iterations. A constant linear
    reparametrization: the optimum is unchanged.
    """
    ps, n = layout.ps, layout.n
    _, _, gs = evaluate(x0, layout, I, J)
    H = np.zeros((n, ps, ps))
    np.add.at(H, J, gs[:, :, None] * gs[:, None, :])
    ridge = 1e-9 * np.maximum(np.trace(H, axis1=1, axis2=2), 1e-300)
    H = H + ridge[:, None, None] * np.eye(ps)
    L = np.linalg.cholesky(H)
    B = np.swapaxes(np.linalg.inv(L), 1, 2)  # L^-T
    nthr = nth - n * ps
    rows = np.concatenate([np.arange(nthr), nthr + np.repeat(np.arange(n * ps), ps)])
    base = nthr + np.arange(n)[:, None, None] * ps
    cols_s = np.broadcast_to(base + np.arange(ps)[None, None, :], (n, ps, ps)).ravel()
    cols = np.concatenate([np.arange(nthr), cols_s])
    vals = np.concatenate([np.ones(nthr), B.ravel()])
    return sp.csr_matrix((vals, (rows, cols)), shape=(nth, nth))


def _device_start(
    init: Geometry, devices: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Device of each receiver and the start of the device offsets and drifts."""
    dev = init.receiver_devices if devices is None else devices
    if dev is None:
        raise InputError("model='tdoa-async' needs devices (or init.receiver_devices)")
    dev = np.asarray(dev)
    if dev.shape != (init.m,) or dev.dtype.kind not in "iu" or (dev.size and dev.min() < 0):
        raise InputError(
            f"devices must be {init.m} non-negative integer device indices (0 = the "
            f"reference device), got shape {dev.shape}"
        )
    dev = dev.astype(int)
    k = int(dev.max()) + 1
    for name in ("device_offsets", "device_drift"):
        v = getattr(init, name)
        if v is not None and (v.size < k or not np.isfinite(v).all()):
            raise InputError(f"init.{name} must have {k} finite entries")
    if (np.bincount(dev, minlength=k) == 0).any():
        raise InputError(f"devices must use every index 0..{k - 1}")
    u0 = np.zeros(k) if init.device_offsets is None else init.device_offsets[:k] - 0.0
    e0 = np.zeros(k) if init.device_drift is None else init.device_drift[:k] - 0.0
    # device 0 is the reference: put the others on its clock
    e0 = (1 + e0) / (1 + e0[0]) - 1
    u0 = u0 - u0[0]
    return dev, u0, e0


def _check_counts(obs: np.ndarray, layout: Layout) -> None:
    rc = obs.sum(1)
    sc = obs.sum(0)
    need_s = layout.d + (1 if layout.tdoa else 0)
    bad_r = np.flatnonzero(rc < 1)
    if bad_r.size:
        raise DegenerateError(
            f"receiver(s) {bad_r.tolist()} have no measurements (all NaN rows): drop them"
        )
    bad_s = np.flatnonzero(sc < need_s)
    if bad_s.size:
        shown = bad_s[:10].tolist()
        more = "" if bad_s.size <= 10 else f" and {bad_s.size - 10} more"
        raise DegenerateError(
            f"sender(s) {shown}{more} have fewer than {need_s} measurements, too few to "
            f"locate them in {layout.d}-D with model {'tdoa' if layout.tdoa else 'toa'}: "
            "drop those columns"
        )
