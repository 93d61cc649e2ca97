"""Recordings on several recorders (``[[devices]]``): detection, association, solving.

Each device has its own clock: it started at its own moment (seconds apart from the
others) and runs at its own rate (drift), possibly at its own sample rate. Steps:

1. **Onsets per device**, on its own clock and sample rate
   (:func:`soundgeom.detectors.detect_onsets`), grouped into the device's own events
   (:func:`soundgeom.detectors.associate`; an event time is the median of its channels').
2. **Coarse clock per device** against the reference (the first device):
   :func:`match_clock` finds the offset that lines up the most event times (every
   difference of a device event and a reference event is a candidate; the winner
   explains the most pairs within the association window), then fits the line
   ``t_device = offset + (1 + drift) t_reference`` to the matched pairs and matches again.
   This needs a few sounds at irregular intervals (as hand claps are).
3. **Events across devices**: each device's audio, resampled to the reference rate when
   its rate differs (:func:`pipeline.recording.resample`, zero phase) and shifted by a
   whole number of samples (its coarse offset at mid-recording), forms one multichannel
   recording on an approximately common clock; :func:`soundgeom.detectors.detect_events`
   (onsets, association, GCC-PHAT over all channel pairs, also across devices) detects
   the events (block by block: :func:`soundgeom.detectors.detect_events_stream`, so the
   common recording is never held whole; a device at another rate is held resampled),
   its association window widened by the clocks' remaining error. The times are then put
   back on each device's own clock (the shift added back, exactly). The onsets of step 1
   read one device at a time.
4. **Solving**: :func:`soundgeom.solvers.calibrate` with ``devices=`` (model
   ``tdoa-async``): each device's offset and, when ``drift = true`` in ``session.toml`` or
   when the information criterion prefers it (``drift`` unset), its drift.

The matrix handed to the solver holds arrival times on each microphone's own device clock
(seconds times c); the solver's convention is
``z_ij = (1 + eps_d)(||r_i - s_j|| + o_j) + u_d``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple, Protocol

import numpy as np

from soundgeom import detectors
from soundgeom.errors import InputError
from soundgeom.solvers import Geometry

from .recording import Recording, _read_audio, resample

__all__ = [
    "DRIFT_BOUND",
    "MIN_MATCHED",
    "Clock",
    "ClockSource",
    "OnsetSource",
    "clock_shifts",
    "common_blocks",
    "detect_devices",
    "detect_on_devices",
    "device_audio",
    "device_rows",
    "match_clock",
    "solve",
]

#: Largest clock drift assumed when widening association windows (dimensionless).
DRIFT_BOUND = 200e-6
#: Fewest events a device must share with the reference device.
MIN_MATCHED = 4
#: Block length (samples) of the event detection on the common clock.
STREAM_BLOCK = 1 << 16
#: Samples of slack added to the association window for the clock's remaining error.
SLACK_S = 0.5e-3


def device_rows(rec: Recording, mics: list[int]) -> list[tuple[int, list[int]]]:
    """``(device index, rows of mics on it)`` for every device with microphones, in order."""
    out = []
    for k in range(len(rec.devices)):
        rows = [r for r, ch in enumerate(mics) if rec.device_of(ch) == k]
        if rows:
            out.append((k, rows))
    return out


def _device_audio(rec: Recording, k: int, chans: list[int]) -> np.ndarray:
    """The device's channels ``chans`` (global indices), at its own rate, (len, frames)."""
    dev = rec.devices[k]
    data = np.vstack([_read_audio(f) for f in dev.files])
    return data[[dev.channels.index(c) for c in chans]]


def _event_times(audio: np.ndarray, fs: float, max_delay: float) -> np.ndarray:
    """The device's own events: median onset time of each (seconds, its clock), sorted."""
    onsets = detectors.detect_onsets(audio, fs)
    ev = detectors.associate(onsets, max_delay)
    if ev.shape[1] == 0:
        return np.zeros(0)
    return np.sort(np.nanmedian(ev, axis=0))


def _matches(t_dev: np.ndarray, pred: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (reference index, device index) with the device event nearest each
    prediction within ``tol`` seconds (each device event used once, nearest first)."""
    if t_dev.size == 0 or pred.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    k = np.clip(np.searchsorted(t_dev, pred), 1, max(t_dev.size - 1, 1))
    lo = np.clip(k - 1, 0, t_dev.size - 1)
    hi = np.clip(k, 0, t_dev.size - 1)
    near = np.where(np.abs(t_dev[lo] - pred) <= np.abs(t_dev[hi] - pred), lo, hi)
    err = np.abs(t_dev[near] - pred)
    order = np.argsort(err)
    used: set[int] = set()
    a, b = [], []
    for j in order:
        if err[j] > tol or near[j] in used:
            continue
        used.add(int(near[j]))
        a.append(int(j))
        b.append(int(near[j]))
    return np.array(a, int), np.array(b, int)


def match_clock(
    t_dev: np.ndarray,
    t_ref: np.ndarray,
    tol: float,
    drift_bound: float = DRIFT_BOUND,
    *,
    candidates: np.ndarray | None = None,
) -> tuple[float, float, int]:
    """Coarse clock of a device from its event times and the reference device's.

    Parameters
    ----------
    t_dev, t_ref : ndarray, shape (n_d,), (n_0,)
        Event times, seconds, each on its own clock, ascending.
    tol : float
        Largest difference of one sound's times on two devices besides the clocks
        (the inter-microphone delay bound), seconds.
    drift_bound : float
        Largest drift considered when matching before the drift is known.
    candidates : ndarray, optional
        Offsets (seconds) to try; default every difference of a device time and a
        reference time (``n_d n_0`` of them). Paired times (one lag per window of
        continuous sound) pass their lags: linear instead of quadratic in the windows.

    Returns
    -------
    offset, drift : float
        ``t_dev ≈ offset + (1 + drift) t_ref`` (seconds, dimensionless).
    matched : int
        Events matched.
    """
    span = float(np.ptp(t_ref)) if t_ref.size else 0.0
    tol0 = tol + drift_bound * span
    if candidates is None:
        cand = (t_dev[:, None] - t_ref[None, :]).ravel()
    else:
        cand = np.asarray(candidates, dtype=float).ravel()
    best = (-1, math.inf, 0.0)
    for d in np.unique(np.round(cand, 6)):
        a, b = _matches(t_dev, t_ref + d, tol0)
        if a.size == 0:
            continue
        spread = float(np.sum(np.abs(t_dev[b] - t_ref[a] - d)))
        if (a.size, -spread) > (best[0], -best[1]):
            best = (a.size, spread, float(d))
    offset, drift = best[2], 0.0
    for _ in range(3):
        a, b = _matches(t_dev, offset + (1 + drift) * t_ref, tol0)
        if a.size < 2:
            break
        x, y = t_ref[a], t_dev[b]
        if np.ptp(x) > 0 and a.size >= 3:
            slope = np.polyfit(x, y, 1)[0]
            drift = float(np.clip(slope - 1, -drift_bound, drift_bound))
            offset = float(np.median(y - (1 + drift) * x))
        else:
            offset = float(np.median(y - x))
        r = y - offset - (1 + drift) * x
        tol0 = tol + 3 * float(np.max(np.abs(r - np.median(r)))) + 1e-4
    a, _ = _matches(t_dev, offset + (1 + drift) * t_ref, tol0)
    return offset, drift, int(a.size)


def device_audio(
    rec: Recording, mics: list[int], feature: Callable[[np.ndarray, int], Any]
) -> tuple[list[Any], list[np.ndarray | None], list[int]]:
    """Each device's audio, read once: a feature of it on its own clock, and its audio at
    the reference device's rate when that differs (held resampled; others are read again
    in blocks by :func:`common_blocks`).

    Parameters
    ----------
    rec : Recording
    mics : list of int
        Microphone channels (recording order).
    feature : callable
        ``feature(x, fs)`` of a device's channels ``x`` (len, samples) at its rate ``fs``.

    Returns
    -------
    features : list
        ``feature`` of each device of :func:`device_rows`, in order.
    audio : list of (ndarray or None)
        The resampled audio (rows of the device's microphones), None at the reference rate.
    lengths : list of int
        Samples of each device at the reference rate.
    """
    groups = device_rows(rec, mics)
    fs0 = rec.devices[groups[0][0]].fs
    feats: list[Any] = []
    audio: list[np.ndarray | None] = []
    lengths: list[int] = []
    for k, rows in groups:
        dev = rec.devices[k]
        x = _device_audio(rec, k, [mics[r] for r in rows])
        feats.append(feature(x, dev.fs))
        if dev.fs != fs0:
            x = np.vstack([resample(ch, dev.fs, fs0) for ch in x])
            audio.append(x)
            lengths.append(x.shape[1])
        else:
            audio.append(None)
            lengths.append(dev.frames)
        del x
    return feats, audio, lengths


def clock_shifts(
    rec: Recording, mics: list[int], clocks: list[tuple[float, float]]
) -> tuple[list[int], float]:
    """Whole-sample shifts onto an approximately common clock, from coarse clocks.

    Parameters
    ----------
    clocks : list of (offset, drift)
        Per device of :func:`device_rows` ``t_device ≈ offset + (1 + drift) t_reference``
        (seconds, dimensionless); the reference's is (0, 0).

    Returns
    -------
    shifts : list of int
        Per device ``s``: common sample ``n`` is the device's sample ``n + s`` (its coarse
        offset at mid-recording, reference-rate samples).
    residual : float
        Largest clock difference the drift leaves over the recording, seconds.
    """
    groups = device_rows(rec, mics)
    ref = rec.devices[groups[0][0]]
    mid = 0.5 * ref.duration
    shifts, residual = [], 0.0
    for off, eps in clocks:
        shifts.append(round((off + eps * mid) * ref.fs))
        residual = max(residual, abs(eps) * max(mid, ref.duration - mid))
    return shifts, residual


def common_blocks(
    rec: Recording,
    mics: list[int],
    audio: list[np.ndarray | None],
    lengths: list[int],
    shifts: list[int],
) -> Iterator[np.ndarray]:
    """The devices' microphones on the common clock, block by block (``len(mics)``,
    :data:`STREAM_BLOCK`): each device shifted by its whole-sample shift (zeros where it
    did not record). Memory: a block per channel (and the resampled devices)."""
    groups = device_rows(rec, mics)
    n_common = max(n - s for n, s in zip(lengths, shifts, strict=True))
    for b0 in range(0, n_common, STREAM_BLOCK):
        b1 = min(b0 + STREAM_BLOCK, n_common)
        out = np.zeros((len(mics), b1 - b0))
        for (_, rows), x, n, s in zip(groups, audio, lengths, shifts, strict=True):
            a, b = max(b0, -s), min(b1, n - s)  # common samples the device covers
            if a >= b:
                continue
            if x is None:
                seg = rec.read(a + s, b + s, [mics[r] for r in rows])
            else:
                seg = x[:, a + s : b + s]
            out[rows, a - b0 : b - b0] = seg
        yield out


class Clock(NamedTuple):
    """A device's coarse clock ``t_device ≈ offset + (1 + drift) t_reference`` (seconds,
    dimensionless), with what the clock source reports about it: ``counts`` (before the
    clock in the device's settings, e.g. ``sounds``, ``matched``) and ``extra`` (after)."""

    offset: float
    drift: float
    counts: dict[str, Any]
    extra: dict[str, Any]


class ClockSource(Protocol):
    """What ties the devices' clocks together and what is detected on the common clock:
    the plug-in of :func:`detect_on_devices` (onsets: :class:`OnsetSource`; continuous
    sound: :class:`pipeline.devices_ambient.SoundSource`)."""

    def feature(self, x: np.ndarray, fs: int) -> Any:
        """What the clock matching needs of a device's channels ``x`` (len, samples) at its
        own rate ``fs`` (read once, by :func:`device_audio`)."""
        ...

    def reference(self, feature: Any, ref: Any) -> Clock:
        """The reference device's (its clock is (0, 0)); raises when it cannot serve."""
        ...

    def clock(self, feature: Any, ref_feature: Any, dev: Any, ref: Any) -> Clock:
        """Device ``dev``'s clock against the reference ``ref``; raises
        :class:`InputError` naming the device when the two cannot be matched."""
        ...

    def detect(
        self,
        rec: Recording,
        mics: list[int],
        blocks: Iterator[np.ndarray],
        fs: int,
        residual: float,
        devices: list[dict[str, Any]],
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Arrival times (len(mics), n) on the common clock (seconds at ``fs``, the
        reference device's rate), confidence and settings, from the microphones' ``blocks``
        on the common clock; ``residual`` is the clock difference the drift leaves (s) and
        ``devices`` the devices' settings so far."""
        ...


def detect_on_devices(
    rec: Recording,
    mics: list[int],
    source: ClockSource,
    *,
    read: tuple[list[Any], list[np.ndarray | None], list[int]] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The one mechanism of the multi-device detectors: coarse clocks, the common clock,
    detection on it (``source``), the times put back on each device's own clock.

    1. Each device read once (:func:`device_audio`): ``source.feature`` of it on its own
       clock (its audio kept resampled when its rate is not the reference's).
    2. Each device's coarse clock against the reference device (the first with
       microphones): ``source.reference`` / ``source.clock``.
    3. Whole-sample shifts onto a common clock (:func:`clock_shifts`) and the microphones
       on it, block by block (:func:`common_blocks`): ``source.detect``.
    4. The arrival times put back on each device's clock (the shift added back exactly).

    Parameters
    ----------
    rec : Recording
        With :attr:`Recording.devices`.
    mics : list of int
        Microphone channels (recording order).
    source : ClockSource
        The event source: onsets (:class:`OnsetSource`) or continuous sound.
    read : tuple, optional
        What :func:`device_audio` returned with ``source.feature`` (the devices read
        already, e.g. for two sources at once).

    Returns
    -------
    arrivals : ndarray, shape (len(mics), n)
        Seconds, each row on its own device's clock (NaN missing).
    confidence : ndarray, shape (len(mics), n)
    settings : dict
        ``source.detect``'s settings and, under ``"devices"``, each device's ``name``,
        ``fs``, the source's counts, ``coarse_offset_s``, ``coarse_drift_ppm``, the source's
        extra entries and ``shift_samples``.
    """
    groups = device_rows(rec, mics)
    feats, audio, lengths = read if read is not None else device_audio(rec, mics, source.feature)
    ref = rec.devices[groups[0][0]]
    clocks, info = [], []
    for (k, _), f in zip(groups, feats, strict=True):
        dev = rec.devices[k]
        c = source.reference(f, ref) if k == groups[0][0] else source.clock(f, feats[0], dev, ref)
        clocks.append((c.offset, c.drift))
        info.append({"name": dev.name, "fs": dev.fs, **c.counts, "coarse_offset_s": c.offset,
                     "coarse_drift_ppm": 1e6 * c.drift, **c.extra})  # fmt: skip
    del feats
    shifts, residual = clock_shifts(rec, mics, clocks)
    for d, s in zip(info, shifts, strict=True):
        d["shift_samples"] = s
    fs0 = ref.fs
    blocks = common_blocks(rec, mics, audio, lengths, shifts)
    arrivals, conf, settings = source.detect(rec, mics, blocks, fs0, residual, info)
    for (_, rows), s in zip(groups, shifts, strict=True):
        arrivals[rows] += s / fs0
    settings["devices"] = info
    return arrivals, conf, settings


class OnsetSource:
    """Onsets as the clock source of :func:`detect_on_devices` (claps, chirps).

    Each device's own events (:func:`_event_times`) tie its clock to the reference's
    (:func:`match_clock`); on the common clock the events are detected over all channels
    (:func:`soundgeom.detectors.detect_events_stream`), the association window widened by
    the clocks' remaining error.

    Parameters
    ----------
    max_delay : float, optional
        Largest inter-microphone delay, seconds (default the detector's).
    """

    def __init__(self, max_delay: float | None) -> None:
        self.max_delay = max_delay
        self.md = float(detectors.stream.DEFAULT_MAX_DELAY if max_delay is None else max_delay)

    def feature(self, x: np.ndarray, fs: int) -> np.ndarray:
        return _event_times(x, fs, self.md)

    def reference(self, t: np.ndarray, ref: Any) -> Clock:
        if t.size < MIN_MATCHED:
            raise InputError(
                f"device {ref.name} (the time reference) has {t.size} sounds detected: "
                f"at least {MIN_MATCHED} are needed to tie the other devices' clocks to it"
            )
        return Clock(0.0, 0.0, {"sounds": int(t.size), "matched": int(t.size)}, {})

    def clock(self, t: np.ndarray, t_ref: np.ndarray, dev: Any, ref: Any) -> Clock:
        off, eps, n = match_clock(t, t_ref, self.md)
        if n < MIN_MATCHED:
            raise InputError(
                f"device {dev.name}: only {n} of its {t.size} sounds match the reference "
                f"device {ref.name}'s {t_ref.size} (at least {MIN_MATCHED} needed): do "
                "the devices record the same sounds, at irregular intervals?"
            )
        return Clock(off, eps, {"sounds": int(t.size), "matched": n}, {})

    def detect(self, rec, mics, blocks, fs, residual, devices):
        delay = self.md + residual + SLACK_S
        ev = detectors.detect_events_stream(blocks, fs, channels=len(mics), max_delay=delay)
        settings = {
            "method": "per-device onsets + clock matching + onsets/association/GCC-PHAT",
            "max_delay_s": self.max_delay,
            "association_window_s": delay,
            "rejected_candidates": int(ev.rejected),
        }
        return ev.times.copy(), ev.confidence, settings


def detect_devices(
    rec: Recording,
    mics: list[int],
    max_delay: float | None,
    *,
    read: tuple[list[Any], list[np.ndarray | None], list[int]] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Events of a recording on several devices: arrival times on each device's clock.

    :func:`detect_on_devices` with :class:`OnsetSource`.

    Parameters
    ----------
    rec : Recording
        With :attr:`Recording.devices`.
    mics : list of int
        Microphone channels (recording order).
    max_delay : float, optional
        Largest inter-microphone delay, seconds (default the detector's).
    read : tuple, optional
        The devices read already (:func:`device_audio` with ``OnsetSource.feature``).

    Returns
    -------
    arrivals : ndarray, shape (len(mics), n)
        Seconds, each row on its own device's clock (NaN missing).
    confidence : ndarray, shape (len(mics), n)
    settings : dict
        The detector's settings and, under ``"devices"``, each device's coarse clock.

    Raises
    ------
    InputError
        A device whose sounds cannot be matched to the reference device's (fewer than
        :data:`MIN_MATCHED` in common), or a reference device without sounds.
    """
    return detect_on_devices(rec, mics, OnsetSource(max_delay), read=read)


def solve(
    M: np.ndarray,
    rec: Recording,
    mics: list[int],
    hint: int | None,
    chain: list[str],
    seed: int = 0,
    dim: int = 3,
) -> Geometry:
    """:func:`soundgeom.solvers.calibrate` with the microphones' devices.

    ``dim``: the space's dimension (``dim`` of ``session.toml``, default 3). The drift is
    estimated when ``session.toml`` says ``drift = true``, left out with
    ``drift = false``, else chosen by the information criterion (``drift=None``).
    """
    from soundgeom.solvers import calibrate

    names = [rec.devices[rec.device_of(ch)].name for ch in mics]
    drift = rec.session.drift
    g = calibrate(M, "tdoa", dim=dim, receiver_dim=hint, seed=seed, devices=names, drift=drift)
    choice = g.metadata["model_choice"]
    how = "given" if choice["forced"] else "chosen by the information criterion"
    d_how = "given in session.toml" if drift is not None else "chosen by the information criterion"
    with_drift = bool(g.metadata.get("devices", {}).get("drift", False))
    est = "estimated" if with_drift else "not estimated"
    chain.append(f"solvers.calibrate: {g.model} ({how}; drift {est}, {d_how})")
    solver = g.metadata.get("solver", "tdoa.calibrate_devices")
    chain.append(f"{solver} (device clocks + RANSAC + bundle adjustment)")
    return g


def summary_devices(g: Geometry, c: float) -> tuple[dict[str, Any], ...]:
    """Each device's offset (s) and drift (ppm) with their 1-sigma, for the summary."""
    if g.device_offsets is None:
        return ()
    K = len(g.device_offsets)
    names = g.device_names or [f"device{k + 1}" for k in range(K)]

    def arr(v):
        return np.full(K, np.nan) if v is None else np.asarray(v, float)

    u, us = arr(g.device_offsets), arr(g.device_offset_std)
    e, es = arr(g.device_drift), arr(g.device_drift_std)
    drifted = bool(g.metadata.get("devices", {}).get("drift", np.any(e != 0)))
    return tuple(
        {
            "name": names[k],
            "offset_s": float(u[k] / c),
            "offset_std_s": float(us[k] / c),
            "drift_ppm": float(1e6 * e[k]),
            "drift_std_ppm": float(1e6 * es[k]),
            "drift_estimated": drifted,
        }
        for k in range(K)
    )
