"""Continuous sound (talk, music) recorded on several devices with their own clocks.

A meeting recorded on three phones while people talk has no claps to tie the phones'
clocks together. The steps (issue 17, item 5):

1. **Coarse clock from the sound** (:func:`lag_track`, :func:`sound_clock`): each device's
   first microphone and the reference device's first microphone, both at
   :data:`ANALYSIS_FS`, are cross-correlated (GCC-PHAT, :func:`detectors.gcc_phat`) over
   long windows (:data:`WINDOW_S`, every :data:`HOP_S`), searching offsets of up to
   :data:`MAX_OFFSET_S` seconds. Each window's lag is the device's clock offset plus the
   source's delay between the two microphones (within the inter-microphone delay bound);
   the lags tracked over the recording go to :func:`pipeline.devices.match_clock` as
   pairs of times of one "sound" on the two clocks, which keeps the offset explaining the
   most windows and fits the drift (the slope of the offset over the recording).
2. **Common clock**: each device shifted by a whole number of samples (resampled to the
   reference rate when its rate differs) as for onsets (:func:`pipeline.devices.common_blocks`).
3. **Frames**: :func:`pipeline.ambient.detect_ambient` (:func:`detectors.ambient_tdoa`) on
   the common clock, all channel pairs, across devices too, with the delay search widened
   by the windows' lag spread about the shift (the drift and the source's delay between
   the devices' first microphones). Within a device a frame's delays are exact TDOAs;
   across devices they carry the remaining clock difference (the offset's error and the
   drift since mid-recording), the same in every pair of the two devices within the frame
   (40 ms), so the triplet checks hold across devices as within one.
4. **One TDOA matrix**: frame ``j`` is a sender; microphone ``i``'s entry is the frame's
   time plus its delay relative to the reference microphone, put back on the device's own
   clock (the whole-sample shift added back exactly). The frames' times are kept (not
   just the delays within a frame) because the drift is seen only through the emission
   times ``o_j`` spreading over the recording. :func:`pipeline.devices.solve` then solves
   the device offsets (and drift) with the microphones and frames in the device-offset
   model of :func:`soundgeom.solvers.calibrate`
   (``z_ij = (1 + eps_d)(||r_i - s_j|| + o_j) + u_d``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from soundgeom import detectors
from soundgeom.errors import InputError

from . import ambient
from .devices import (
    MIN_MATCHED,
    SLACK_S,
    Clock,
    OnsetSource,
    detect_on_devices,
    device_audio,
    device_rows,
    match_clock,
)
from .recording import resample

if TYPE_CHECKING:
    from .recording import Recording

__all__ = [
    "ANALYSIS_FS",
    "HOP_S",
    "MAX_OFFSET_S",
    "WINDOW_S",
    "SoundSource",
    "detect_devices_ambient",
    "lag_track",
    "sound_clock",
]

#: Sample rate of the coarse clock matching, Hz (speech and music carry most of their
#: energy below 4 kHz; 125 us per sample is ample for a coarse clock).
ANALYSIS_FS = 8000
#: Window and hop of the coarse matching, seconds: long enough to hold a few words, short
#: enough that a walking source's delay between two devices moves little (<= ~2 ms/s).
WINDOW_S = 2.0
HOP_S = 1.0
#: Margin on the windows' lag spread for a frame's delay search, seconds: how far a
#: frame's delay can stray from its window's average as the source moves (~2 ms/s at
#: most for a walking talker, over half a window's hop).
LAG_MARGIN_S = 1e-3
#: The windows' jitter: fractional parts of multiples of the golden ratio.
GOLDEN = 0.5 * (1 + 5**0.5)
#: Largest start offset between two devices searched, seconds.
MAX_OFFSET_S = 10.0


def lag_track(
    x_dev: np.ndarray,
    x_ref: np.ndarray,
    fs: float,
    *,
    max_offset_s: float = MAX_OFFSET_S,
    window_s: float = WINDOW_S,
    hop_s: float = HOP_S,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The offset of one device's clock against the reference's, window by window.

    Window ``k`` starts at ``(k + j_k / 2) hop`` of the device's signal, ``j_k`` in
    ``[0, 1)`` the fractional part of ``k`` times the golden ratio (a fixed, irregular
    jitter: evenly spaced windows would line up as well with an offset wrong by whole
    hops, :func:`pipeline.devices.match_clock` needs irregular intervals); it is matched
    by GCC-PHAT against the reference signal within ``± max_offset_s`` of the same clock
    reading.

    Parameters
    ----------
    x_dev, x_ref : ndarray, shape (samples,)
        One microphone of the device and one of the reference device, both at ``fs``,
        each sample 0 at its own clock's 0.
    fs : float
        Sample rate, Hz.
    max_offset_s, window_s, hop_s : float
        Largest offset searched, window and hop, seconds.

    Returns
    -------
    t_dev : ndarray, shape (k,)
        Centre of each window, seconds on the device's clock.
    lag : ndarray, shape (k,)
        ``t_device - t_reference`` of the window's sound, seconds (NaN: silent window).
    peak : ndarray, shape (k,)
        The GCC-PHAT peak height (0 for a silent window).

    Raises
    ------
    InputError
        Bad window, hop or offset, or a device signal shorter than one window.
    """
    if not (math.isfinite(window_s) and window_s > 0 and math.isfinite(hop_s) and hop_s > 0):
        raise InputError(f"window and hop must be positive seconds, got {window_s}, {hop_s}")
    if not (math.isfinite(max_offset_s) and max_offset_s > 0):
        raise InputError(f"max_offset_s must be positive seconds, got {max_offset_s}")
    x_dev, x_ref = np.asarray(x_dev, float), np.asarray(x_ref, float)
    W, H, M = round(window_s * fs), round(hop_s * fs), round(max_offset_s * fs)
    if x_dev.size < W:
        raise InputError(
            f"the device's recording ({x_dev.size / fs:.2f} s) is shorter than one clock "
            f"matching window ({window_s} s)"
        )
    ref = np.concatenate([np.zeros(M), x_ref, np.zeros(M + W)])  # ref sample n at n + M
    k = np.arange(max(0, (x_dev.size - W) // H + 1))
    starts = np.round((k + 0.5 * ((k * GOLDEN) % 1.0)) * H).astype(np.int64)
    starts = starts[starts + W <= x_dev.size]
    lag, peak = np.full(starts.size, np.nan), np.zeros(starts.size)
    pad = np.zeros(M)
    for k, a in enumerate(starts):
        y = x_dev[a : a + W]
        x = ref[a : a + W + 2 * M]  # reference clock a - M .. a + W + M
        if not (np.any(y) and np.any(x)):
            continue
        # y padded by M in front: a delay D of it against x is the offset itself
        d, p = detectors.gcc_phat(
            x, np.concatenate([pad, y]), fs, max_delay=M / fs, interp="parabolic"
        )
        lag[k], peak[k] = d, p
    return (starts + 0.5 * W) / fs, lag, peak


def sound_clock(
    x_dev: np.ndarray,
    x_ref: np.ndarray,
    fs: float,
    tol: float,
    **kwargs: Any,
) -> tuple[float, float, int, int, float]:
    """Coarse clock of a device from continuous sound: :func:`lag_track` then
    :func:`pipeline.devices.match_clock`.

    Each window is one "sound" heard at ``t_dev`` on the device's clock and at
    ``t_dev - lag`` on the reference's; :func:`match_clock` keeps the offset that lines up
    the most windows within ``tol`` and fits the drift to them (outlier windows, whose
    lags are those of a reflection or of nothing, are left out). The windows' irregular
    spacing makes the matching unambiguous. The drift fitted here is coarse:
    the source's delay between the two microphones (up to ``tol``) moves the lags too.

    Parameters
    ----------
    x_dev, x_ref, fs
        As :func:`lag_track`.
    tol : float
        Largest delay of one sound between the two microphones besides the clocks (the
        inter-microphone delay bound), seconds.
    **kwargs
        ``max_offset_s``, ``window_s``, ``hop_s`` of :func:`lag_track`.

    Returns
    -------
    offset, drift : float
        ``t_device ≈ offset + (1 + drift) t_reference`` (seconds, dimensionless).
    matched, windows : int
        Windows the clock explains (within ``tol``), and windows with sound.
    spread : float
        Largest difference of an explained window's lag from the clock's offset at
        mid-recording, seconds: how far a constant shift is off during the recording
        (besides the source's delay, within ``tol``).
    """
    t_dev, lag, _ = lag_track(x_dev, x_ref, fs, **kwargs)
    ok = np.isfinite(lag)
    t_dev, lag = t_dev[ok], lag[ok]
    t_ref = t_dev - lag
    order = np.argsort(t_ref)
    # each window's own lag is a candidate offset (not every pair of window times)
    offset, drift, _ = match_clock(t_dev, t_ref[order], tol, candidates=lag)
    res = lag - (offset + drift * t_ref)
    inl = np.abs(res) <= tol
    n = int(inl.sum())
    mid = 0.5 * (t_ref.min() + t_ref.max()) if t_ref.size else 0.0
    spread = float(np.max(np.abs(lag[inl] - offset - drift * mid))) if n else math.inf
    return offset, drift, n, int(ok.sum()), spread


class SoundSource:
    """Continuous sound as the clock source of :func:`pipeline.devices.detect_on_devices`.

    Each device's first microphone at :data:`ANALYSIS_FS` ties its clock to the reference
    device's (:func:`sound_clock`); on the common clock the frames are detected by
    :func:`pipeline.ambient.detect_ambient`, the delay searched widened by the windows'
    lag spread (steps 1-4 of the module's description).

    Parameters
    ----------
    max_delay : float, optional
        Largest inter-microphone delay, seconds (default
        :data:`pipeline.ambient.DEFAULT_MAX_DELAY`).
    onsets : int, optional
        How many onset events were found (when the ambient path was chosen automatically).
    """

    def __init__(self, max_delay: float | None, onsets: int | None = None) -> None:
        self.max_delay, self.onsets = max_delay, onsets
        self.md = float(ambient.DEFAULT_MAX_DELAY if max_delay is None else max_delay)

    def feature(self, x: np.ndarray, fs: int) -> np.ndarray:
        return resample(x[0], fs, ANALYSIS_FS)

    def reference(self, y: np.ndarray, ref: Any) -> Clock:
        return Clock(0.0, 0.0, {"windows": 0, "matched": 0}, {"lag_spread_s": 0.0})

    def clock(self, y: np.ndarray, y_ref: np.ndarray, dev: Any, ref: Any) -> Clock:
        off, eps, n, w, b = sound_clock(y, y_ref, ANALYSIS_FS, self.md)
        if n < MIN_MATCHED:
            raise InputError(
                f"device {dev.name}: only {n} of its {w} windows of sound line up with "
                f"the reference device {ref.name}'s (at least {MIN_MATCHED} needed): do "
                f"the devices record the same sound, started within {MAX_OFFSET_S:g} s "
                "of each other?"
            )
        return Clock(off, eps, {"windows": w, "matched": n}, {"lag_spread_s": b})

    def detect(self, rec, mics, blocks, fs, residual, devices):
        # a frame's delay of microphone i (device d, first microphone a) against the
        # reference microphone 0 is (clock_d - shift_d) + tau_a0 + tau_ia: the first two
        # are what the windows' lags measure about the shift (within the spread, plus what
        # the source moves within a window), the last is within md
        md = self.md
        spread = max(d["lag_spread_s"] for d in devices)
        delay = md + spread + LAG_MARGIN_S + SLACK_S
        if math.ceil(delay * fs) + 1 >= round(ambient.FRAME_S * fs):
            raise InputError(
                f"the delay to search in a frame ({1e3 * delay:.1f} ms: the inter-microphone "
                f"bound {1e3 * md:.1f} ms plus the clock lags' spread {1e3 * spread:.1f} ms) "
                f"is not shorter than the {1e3 * ambient.FRAME_S:.0f} ms frame: give "
                "reference.csv (the aperture) or check that the devices record the same sound"
            )
        Z, conf, settings = ambient.detect_ambient(
            rec, mics, delay, onsets=self.onsets, audio=blocks, fs=fs
        )
        arrivals = settings["_ambient"].times[None, :] + Z
        settings.update(
            {
                "method": "ambient on devices: clock matching on the sound + windowed "
                "GCC-PHAT on the common clock + triplet consistency",
                "max_delay_s": self.max_delay,
                "frame_max_delay_s": delay,
                "clock_matching": {
                    "analysis_fs": ANALYSIS_FS,
                    "window_s": WINDOW_S,
                    "hop_s": HOP_S,
                    "max_offset_s": MAX_OFFSET_S,
                },
            }
        )
        return arrivals, conf, settings


def detect_devices_ambient(
    rec: Recording,
    mics: list[int],
    max_delay: float | None,
    *,
    onsets: int | None = None,
    read: tuple[list[Any], list[np.ndarray | None], list[int]] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Frames of continuous sound on several devices: arrival times on each device's clock.

    :func:`pipeline.devices.detect_on_devices` with :class:`SoundSource`.

    Parameters
    ----------
    rec : Recording
        With :attr:`Recording.devices`.
    mics : list of int
        Microphone channels (recording order); the first is the reference microphone (on
        the reference device).
    max_delay : float, optional
        Largest inter-microphone delay, seconds (default
        :data:`pipeline.ambient.DEFAULT_MAX_DELAY`).
    onsets : int, optional
        How many onset events were found (when the ambient path was chosen automatically).
    read : tuple, optional
        The devices read already (:func:`pipeline.devices.device_audio` with
        ``SoundSource.feature``).

    Returns
    -------
    arrivals : ndarray, shape (len(mics), n)
        Per selected frame, the frame's time plus each microphone's delay relative to the
        reference microphone, seconds on the microphone's own device clock (NaN missing).
    confidence : ndarray, shape (len(mics), n)
    settings : dict
        As :func:`pipeline.ambient.detect_ambient` (``_ambient`` holds the frames on the
        common clock), plus ``devices`` (each device's coarse clock: ``coarse_offset_s``,
        ``coarse_drift_ppm``, ``windows``, ``matched``, ``shift_samples``) and
        ``frame_max_delay_s`` (the delay searched in a frame).

    Raises
    ------
    InputError
        A device whose sound cannot be matched to the reference device's (fewer than
        :data:`pipeline.devices.MIN_MATCHED` windows explained by one clock).
    """
    ref = rec.devices[device_rows(rec, mics)[0][0]]
    if mics[0] not in ref.channels:
        raise InputError("the first microphone must be on the reference (first) device")
    return detect_on_devices(rec, mics, SoundSource(max_delay, onsets), read=read)


def detect_devices_sources(
    rec: Recording, mics: list[int], max_delay: float | None
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Devices: onsets (:func:`pipeline.devices.detect_devices`) or continuous sound
    (:func:`detect_devices_ambient`), by ``sources`` in ``session.toml`` ("auto": the sound
    when the onsets are too few, or too few to tie the devices' clocks)."""
    from .devices import detect_devices

    how = rec.session.sources or "auto"
    if how == "ambient":
        return detect_devices_ambient(rec, mics, max_delay)
    if how == "onsets":
        return detect_devices(rec, mics, max_delay)
    # the devices are read once, for both sources (the sound's is a channel at 8 kHz each)
    on, snd = OnsetSource(max_delay), SoundSource(max_delay)
    both, audio, lengths = device_audio(rec, mics, lambda x, fs: (on.feature(x, fs),
                                                                  snd.feature(x, fs)))  # fmt: skip
    onsets_read = ([f[0] for f in both], audio, lengths)
    sound_read = ([f[1] for f in both], audio, lengths)
    del both
    try:
        arrivals, conf, settings = detect_devices(rec, mics, max_delay, read=onsets_read)
    except InputError as exc:  # the onsets cannot tie the clocks: the sound may
        try:
            arrivals, conf, settings = detect_devices_ambient(
                rec, mics, max_delay, onsets=0, read=sound_read
            )
        except InputError:
            raise exc from None
        settings["reason"] = f"the onsets cannot tie the devices' clocks ({exc}): continuous sound"
        return arrivals, conf, settings
    if ambient.too_few_onsets(arrivals):
        n = int(arrivals.shape[1])
        return detect_devices_ambient(rec, mics, max_delay, onsets=n, read=sound_read)
    return arrivals, conf, settings
