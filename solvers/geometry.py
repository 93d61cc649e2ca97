"""The one result type that carries geometry through every stage of soundgeom."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["Geometry"]


def _as_points(name: str, x: Any) -> np.ndarray:
    a = np.array(x, dtype=float, copy=True)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise InputError(f"{name} must have shape (k, d), got an array of shape {np.shape(x)}")
    return a


@dataclass
class Geometry:
    """Receiver and sender positions, with everything a later stage learned about them.

    Coordinates are in metres. All solvers, refinement, alignment and the pipeline take and
    return this type; optional fields stay ``None`` until a stage fills them.

    Parameters
    ----------
    receivers : ndarray, shape (m, d)
        Receiver (microphone) positions, metres.
    senders : ndarray, shape (n, d)
        Sender (speaker, clap, sound event) positions, metres.
    offsets : ndarray, shape (n,), optional
        Per-sender offset in metres for the TDOA model ``z_ij = ||r_i - s_j|| + o_j``
        (the emission time times the speed of sound, on the recording's clock).
    receiver_dim : int, optional
        ``p`` when the receivers are known to span a ``p``-dimensional affine subspace and the
        coordinates are expressed so that their last ``d - p`` coordinates are zero. Senders
        are then determined only up to a mirror in that subspace (the sign of each sender's
        last coordinate); :func:`solvers.align.compare` resolves it per sender.
    residuals : ndarray, shape (m, n), optional
        Measured minus modelled value for each entry, metres (NaN where missing).
    inliers : ndarray of bool, shape (m, n), optional
        Entries used by the estimate.
    receiver_cov : ndarray, shape (m, d, d), optional
        Covariance of each receiver position, m^2.
    sender_cov : ndarray, shape (n, d, d), optional
        Covariance of each sender position, m^2.
    offset_std : ndarray, shape (n,), optional
        1-sigma uncertainty of each offset, metres.
    receiver_names, sender_names : list of str, optional
        Labels used when writing results.
    model : str, optional
        The measurement model and sub-model that produced the geometry, e.g. ``"toa"``,
        ``"toa-receivers-planar"``, ``"tdoa"``; set by :func:`soundgeom.solvers.calibrate`.
    noise_m : float, optional
        Estimated 1-sigma measurement noise, metres (the scale of the inlier decisions).
    receiver_flags, sender_flags : list of str, optional
        One entry per node: ``""`` for a node its observations determine, otherwise a short
        reason, e.g. ``"undetermined: 8 of 8 entries rejected"`` (the position is NaN) or
        ``"range undetermined, direction only"`` (placed, but weakly determined along one
        direction).
    receiver_devices : ndarray of int, shape (m,), optional
        Asynchronous devices (``model="tdoa-async"``): the device of each receiver, an
        index into ``device_names`` / ``device_offsets``; device 0 is the time reference.
    device_names : list of str, optional
        Label of each of the ``K`` devices.
    device_offsets : ndarray, shape (K,), optional
        Start offset ``u_d`` of each device's clock against the reference, metres (times
        the speed of sound), in the model ``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d``;
        0 for the reference.
    device_drift : ndarray, shape (K,), optional
        Clock drift ``eps_d`` of each device against the reference (dimensionless; 1e-6 is
        1 ppm); 0 for the reference.
    device_offset_std, device_drift_std : ndarray, shape (K,), optional
        Their 1-sigma uncertainties (metres, dimensionless).
    latency_m, latency_std_m : float, optional
        TOA with a latency (``calibrate(..., latency=True)``): the delay common to every
        entry, ``D_ij = ||r_i - s_j|| + latency_m`` (metres: seconds times the speed of
        sound), and its 1-sigma.
    receiver_delays_m, receiver_delays_std_m : ndarray, shape (m,), optional
        TDOA with a constant delay per receiver (``calibrate(..., receiver_delays=True)``):
        ``z_ij = ||r_i - s_j|| + d_i + o_j`` (metres: a channel's latency or acoustic
        centre times the speed of sound), receiver 0 the reference (``d_0 = 0``), and
        their 1-sigma.
    metadata : dict
        Free-form provenance: solver chain, settings, stopping reasons.

    Examples
    --------
    >>> import numpy as np
    >>> from soundgeom.solvers import Geometry
    >>> g = Geometry(receivers=np.zeros((3, 3)), senders=np.ones((2, 3)))
    >>> g.m, g.n, g.dim
    (3, 2, 3)
    >>> g.distances().shape
    (3, 2)
    """

    receivers: np.ndarray
    senders: np.ndarray
    offsets: np.ndarray | None = None
    receiver_dim: int | None = None
    residuals: np.ndarray | None = None
    inliers: np.ndarray | None = None
    receiver_cov: np.ndarray | None = None
    sender_cov: np.ndarray | None = None
    offset_std: np.ndarray | None = None
    receiver_names: list[str] | None = None
    sender_names: list[str] | None = None
    model: str | None = None
    noise_m: float | None = None
    receiver_flags: list[str] | None = None
    sender_flags: list[str] | None = None
    receiver_devices: np.ndarray | None = None
    device_names: list[str] | None = None
    device_offsets: np.ndarray | None = None
    device_drift: np.ndarray | None = None
    device_offset_std: np.ndarray | None = None
    device_drift_std: np.ndarray | None = None
    latency_m: float | None = None
    latency_std_m: float | None = None
    receiver_delays_m: np.ndarray | None = None
    receiver_delays_std_m: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.receivers = _as_points("receivers", self.receivers)
        self.senders = _as_points("senders", self.senders)
        if self.receivers.shape[1] != self.senders.shape[1]:
            raise InputError(
                f"receivers and senders must have the same dimension, got "
                f"{self.receivers.shape[1]} and {self.senders.shape[1]}"
            )
        if self.offsets is not None:
            self.offsets = np.array(self.offsets, dtype=float).reshape(-1)
            if self.offsets.shape != (self.n,):
                raise InputError(f"offsets must have shape ({self.n},), got {self.offsets.shape}")
        if self.receiver_dim is not None:
            self.receiver_dim = int(self.receiver_dim)
            if not 0 <= self.receiver_dim <= self.dim:
                raise InputError(
                    f"receiver_dim must lie in [0, {self.dim}], got {self.receiver_dim}"
                )
        for name in ("receiver_names", "sender_names", "receiver_flags", "sender_flags"):
            names = getattr(self, name)
            if names is not None:
                names = [str(s) for s in names]
                want = self.m if name.startswith("receiver") else self.n
                if len(names) != want:
                    raise InputError(f"{name} must have {want} entries, got {len(names)}")
                setattr(self, name, names)
        self._check_devices()

    def _check_devices(self) -> None:
        if self.receiver_devices is not None:
            dev = np.array(self.receiver_devices, dtype=int).reshape(-1)
            if dev.shape != (self.m,) or (dev.size and dev.min() < 0):
                raise InputError(
                    f"receiver_devices must be {self.m} non-negative device indices, got "
                    f"shape {dev.shape}"
                )
            self.receiver_devices = dev
        for name in _RECEIVER_ARRAYS:
            v = getattr(self, name)
            if v is not None:
                v = np.array(v, dtype=float).reshape(-1)
                if v.size != self.m:
                    raise InputError(f"{name} must have {self.m} entries (one per receiver)")
                setattr(self, name, v)
        k = None
        for name in _DEVICE_ARRAYS:
            v = getattr(self, name)
            if v is not None:
                v = np.array(v, dtype=float).reshape(-1)
                if k is not None and v.size != k:
                    raise InputError(f"{name} must have {k} entries (one per device)")
                k = v.size
                setattr(self, name, v)
        if self.device_names is not None:
            self.device_names = [str(s) for s in self.device_names]
            if k is not None and len(self.device_names) != k:
                raise InputError(f"device_names must have {k} entries (one per device)")
            k = len(self.device_names)
        if self.receiver_devices is not None and k is not None and self.m:
            if self.receiver_devices.max() >= k:
                raise InputError(f"receiver_devices refers to device >= {k} devices")

    # ------------------------------------------------------------------ shape
    @property
    def m(self) -> int:
        """Number of receivers."""
        return int(self.receivers.shape[0])

    @property
    def n(self) -> int:
        """Number of senders."""
        return int(self.senders.shape[0])

    @property
    def dim(self) -> int:
        """Dimension ``d`` of the coordinates."""
        return int(self.receivers.shape[1])

    @property
    def points(self) -> np.ndarray:
        """All positions stacked, receivers first: shape (m + n, d), metres."""
        return np.vstack([self.receivers, self.senders])

    # ---------------------------------------------------------------- model
    def distances(self) -> np.ndarray:
        """Receiver–sender distances ``||r_i - s_j||``, shape (m, n), metres."""
        diff = self.receivers[:, None, :] - self.senders[None, :, :]
        return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))

    def tdoa(self) -> np.ndarray:
        """Modelled TDOA matrix ``||r_i - s_j|| + o_j``, shape (m, n), metres.

        Raises
        ------
        InputError
            If the geometry has no offsets.
        """
        if self.offsets is None:
            raise InputError("this geometry has no offsets: it is a TOA geometry")
        return self.distances() + self.offsets[None, :]

    # ------------------------------------------------------------- transform
    def transformed(
        self,
        rotation: np.ndarray | None = None,
        translation: np.ndarray | None = None,
        scale: float = 1.0,
    ) -> Geometry:
        """Return a copy with every point mapped by ``x -> scale * R x + t``.

        Offsets are multiplied by ``scale``; covariances are rotated and scaled. The
        ``receiver_dim`` tag is dropped unless the map keeps the last coordinates zero.

        Parameters
        ----------
        rotation : ndarray, shape (d, d), optional
            Orthogonal matrix (a reflection is allowed). Identity when omitted.
        translation : ndarray, shape (d,), optional
            Metres. Zero when omitted.
        scale : float
            Unitless scale factor.
        """
        d = self.dim
        R = np.eye(d) if rotation is None else np.asarray(rotation, dtype=float)
        t = np.zeros(d) if translation is None else np.asarray(translation, dtype=float)
        if R.shape != (d, d) or t.shape != (d,):
            raise InputError(f"transform must be ({d}, {d}) and ({d},) for {d}-D geometry")
        out = self.copy()
        out.receivers = scale * self.receivers @ R.T + t
        out.senders = scale * self.senders @ R.T + t
        if self.offsets is not None:
            out.offsets = scale * self.offsets
        if self.offset_std is not None:
            out.offset_std = abs(scale) * self.offset_std
        if self.device_offsets is not None:  # metres; drifts are dimensionless
            out.device_offsets = scale * self.device_offsets
        if self.device_offset_std is not None:
            out.device_offset_std = abs(scale) * self.device_offset_std
        if self.latency_m is not None:
            out.latency_m = scale * self.latency_m
        if self.latency_std_m is not None:
            out.latency_std_m = abs(scale) * self.latency_std_m
        if self.receiver_delays_m is not None:
            out.receiver_delays_m = scale * self.receiver_delays_m
        if self.receiver_delays_std_m is not None:
            out.receiver_delays_std_m = abs(scale) * self.receiver_delays_std_m
        for name in ("receiver_cov", "sender_cov"):
            cov = getattr(self, name)
            if cov is not None:
                setattr(out, name, scale**2 * np.einsum("ab,kbc,dc->kad", R, cov, R))
        if self.receiver_dim is not None and self.receiver_dim < d:
            p = self.receiver_dim
            keeps = np.allclose(R[p:, :p], 0) and np.allclose(t[p:], 0)
            if not keeps:
                out.receiver_dim = None
        return out

    def padded(self, dim: int = 3) -> Geometry:
        """A copy embedded in ``dim`` dimensions by appending zero coordinates.

        A solution on a line or in a plane (e.g. receivers on a line, senders in the plane)
        becomes 3-D for writing ``x,y,z``; covariances get zero rows and columns.
        """
        if dim < self.dim:
            raise InputError(f"cannot pad {self.dim}-D geometry to {dim}-D")
        out = self.copy()
        k = dim - self.dim
        if k == 0:
            return out
        out.receivers = np.pad(self.receivers, ((0, 0), (0, k)))
        out.senders = np.pad(self.senders, ((0, 0), (0, k)))
        for name in ("receiver_cov", "sender_cov"):
            cov = getattr(self, name)
            if cov is not None:
                setattr(out, name, np.pad(cov, ((0, 0), (0, k), (0, k))))
        return out

    def copy(self) -> Geometry:
        """Deep copy (arrays and metadata are copied)."""
        kw = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.copy()
            elif isinstance(v, (list, dict)):
                v = _deepcopy(v)
            kw[f.name] = v
        return Geometry(**kw)

    # --------------------------------------------------------------- display
    def _display_rows(self) -> list[tuple[str, str]]:
        """(label, value) pairs of the short summary shown by ``repr`` and in notebooks."""
        rows = [("receivers", _count(self.receivers, self.receiver_flags))]
        rows.append(("senders", _count(self.senders, self.sender_flags)))
        rows.append(
            (
                "dimension",
                str(self.dim)
                + (
                    f" (receivers in {self.receiver_dim}-D)"
                    if self.receiver_dim is not None and self.receiver_dim < self.dim
                    else ""
                ),
            )
        )
        if self.model:
            rows.append(("model", self.model))
        if self.noise_m is not None and np.isfinite(self.noise_m):
            rows.append(("noise (1-sigma)", _mm(self.noise_m)))
        if self.residuals is not None:
            r = self.residuals
            use = np.isfinite(r) if self.inliers is None else (self.inliers & np.isfinite(r))
            if use.any():
                rms = float(np.sqrt(np.mean(r[use] ** 2)))
                rows.append(("residual RMS", f"{_mm(rms)} over {int(use.sum())} entries"))
        for side, cov in (("receiver", self.receiver_cov), ("sender", self.sender_cov)):
            if cov is not None:
                sd = np.sqrt(np.trace(cov, axis1=1, axis2=2))
                sd = sd[np.isfinite(sd)]
                if sd.size:
                    rows.append((f"{side} 1-sigma, median", _mm(float(np.median(sd)))))
        if self.offsets is not None:
            rows.append(("offsets", f"{int(np.isfinite(self.offsets).sum())} (TDOA)"))
        if self.device_offsets is not None:
            rows.append(("devices", f"{self.device_offsets.size} (own clocks)"))
        if self.receiver_delays_m is not None:
            d = self.receiver_delays_m[np.isfinite(self.receiver_delays_m)]
            big = f"largest {_mm(float(np.abs(d).max()))}" if d.size else "none finite"
            rows.append(("receiver delays", f"{d.size} ({big}, receiver 1 the reference)"))
        for side, flags in (("receiver", self.receiver_flags), ("sender", self.sender_flags)):
            names = self.receiver_names if side == "receiver" else self.sender_names
            noted = [(i, f) for i, f in enumerate(flags or []) if f]
            if noted:
                txt = "; ".join(
                    f"{names[i] if names else f'{side}{i + 1}'}: {f}" for i, f in noted[:3]
                )
                more = f" (+{len(noted) - 3} more)" if len(noted) > 3 else ""
                rows.append((f"{side} flags", txt + more))
        return rows

    def __repr__(self) -> str:
        rows = self._display_rows()
        head = f"Geometry({rows[0][1]} receivers, {rows[1][1]} senders, {self.dim}-D"
        rest = [f"{k} {v}" for k, v in rows[3:]]
        return head + ("" if not rest else ",\n  " + ",\n  ".join(rest)) + ")"

    def _repr_html_(self) -> str:
        import html

        body = "".join(
            f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
            f"<td style='text-align:left'>{html.escape(v)}</td></tr>"
            for k, v in self._display_rows()
        )
        return f"<table class='soundgeom-geometry'><caption>Geometry</caption>{body}</table>"

    # ------------------------------------------------------------ serialize
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (arrays as nested lists, NaN as ``None``).

        The device fields appear only when set (a synchronous geometry's dictionary is
        unchanged by them).
        """
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in (*_DEVICE_ARRAYS, *_DEVICE_OTHER, *_RECEIVER_ARRAYS):
                continue
            out[f.name] = _jsonable(v)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Geometry:
        """Inverse of :meth:`to_dict`."""
        kw: dict[str, Any] = {}
        array_fields = {
            "receivers",
            "senders",
            "offsets",
            "residuals",
            "inliers",
            "receiver_cov",
            "sender_cov",
            "offset_std",
            *_DEVICE_ARRAYS,
            *_RECEIVER_ARRAYS,
        }
        for f in dataclasses.fields(cls):
            if f.name not in data or data[f.name] is None:
                continue
            v = data[f.name]
            if f.name in array_fields:
                dtype = bool if f.name == "inliers" else float
                v = np.array(_unnull(v), dtype=dtype)
            kw[f.name] = v
        return cls(**kw)


#: Per-device arrays (float) and the other device fields, written only when set.
_DEVICE_ARRAYS = ("device_offsets", "device_drift", "device_offset_std", "device_drift_std")
_DEVICE_OTHER = ("receiver_devices", "device_names", "latency_m", "latency_std_m")
#: Per-receiver arrays (float), written only when set.
_RECEIVER_ARRAYS = ("receiver_delays_m", "receiver_delays_std_m")


def _mm(x: float) -> str:
    """A length in metres shown in millimetres with 3 significant digits."""
    return f"{1000 * x:.3g} mm"


def _count(points: np.ndarray, flags: list[str] | None) -> str:
    """``"7"``, or ``"7 (2 undetermined)"`` when some positions are NaN."""
    k = int(points.shape[0])
    nan = int((~np.isfinite(points).all(axis=1)).sum())
    return f"{k}" if not nan else f"{k} ({nan} undetermined)"


def _deepcopy(v: Any) -> Any:
    import copy

    return copy.deepcopy(v)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f":
            return (
                [_jsonable(x) for x in v]
                if v.ndim > 1
                else [None if not np.isfinite(x) else float(x) for x in v]
            )
        return v.tolist()
    if isinstance(v, (np.floating, float)):
        return None if not np.isfinite(v) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def _unnull(v: Any) -> Any:
    if v is None:
        return np.nan
    if isinstance(v, list):
        return [_unnull(x) for x in v]
    return v
