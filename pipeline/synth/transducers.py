"""Real transducers for the simulated rooms: directivity, band limits, acoustic centre, latency.

The ideal simulation has omnidirectional point sources and microphones, flat responses and
emissions exactly at the start times of ``session.toml``. :class:`Transducers` describes
what a real set-up adds, and :func:`apply` turns a scene's nominal emissions into the
physical ones:

- **directivity** (pyroomacoustics cardioid family, frequency independent): loudspeakers
  face the microphones' centroid, microphones face up (+z);
- **band-limited loudspeaker**: a 2nd-order Butterworth high-pass and low-pass, applied as
  recursive (minimum-phase) filters to the emitted signal, so the response has group delay
  and the peak of the compressed pulse comes after its onset;
- **acoustic centre**: sound radiates from a point ``centre_offset_m`` in front of the
  loudspeaker's reference point (the point in ``reference.csv``) along its axis;
- **output latency**: every emission leaves the loudspeaker ``latency_s`` after the start
  time written in ``session.toml`` (rounded to the sample grid; the sound card's unknown
  output-to-input delay).

>>> from soundgeom.pipeline.synth.transducers import REAL
>>> REAL.latency_s, REAL.centre_offset_m
(0.0025, 0.03)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import signal as sps

from soundgeom.errors import InputError

__all__ = ["IDEAL", "KINDS", "REAL", "Transducers", "directivity", "group_delay_s", "speaker_sos"]

KINDS = ("ideal", "real")


@dataclass(frozen=True)
class Transducers:
    """What real loudspeakers, microphones and sound card add to a simulated recording.

    Attributes
    ----------
    speaker_p : float
        Loudspeaker directivity, cardioid family ``p + (1 - p) cos(angle)``: 1 omni, 0.5
        cardioid.
    mic_p : float
        Microphone directivity, same family (1 omni).
    highpass_hz, lowpass_hz : float or None
        Corners of the loudspeaker's 2nd-order Butterworth high-pass and low-pass, Hz
        (None: no such filter; a low-pass at or above ``fs / 2`` is left out).
    centre_offset_m : float
        Acoustic centre in front of the reference point along the loudspeaker's axis, m.
    latency_s : float
        Output latency: emission after the nominal start time, seconds (>= 0).
    """

    speaker_p: float = 1.0
    mic_p: float = 1.0
    highpass_hz: float | None = None
    lowpass_hz: float | None = None
    centre_offset_m: float = 0.0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("speaker_p", "mic_p"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 <= v <= 1.0):
                raise InputError(f"{name} must lie in [0, 1] (1 = omnidirectional), got {v}")
        for name in ("highpass_hz", "lowpass_hz"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive frequency in Hz, got {v}")
        if not np.isfinite(self.centre_offset_m) or abs(self.centre_offset_m) > 0.5:
            raise InputError(f"centre_offset_m must be within 0.5 m, got {self.centre_offset_m}")
        if not (np.isfinite(self.latency_s) and 0 <= self.latency_s < 1.0):
            raise InputError(f"latency_s must lie in [0, 1) seconds, got {self.latency_s}")

    @property
    def ideal(self) -> bool:
        return self == IDEAL

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


IDEAL = Transducers()
REAL = Transducers(
    speaker_p=0.6,
    mic_p=0.9,
    highpass_hz=120.0,
    lowpass_hz=14000.0,
    centre_offset_m=0.03,
    latency_s=0.0025,
)
"""A small active loudspeaker and MEMS microphones on a USB sound card."""


def named(kind: str | Transducers | None) -> Transducers:
    """``"ideal"``, ``"real"`` or a :class:`Transducers` (None: ideal)."""
    if kind is None:
        return IDEAL
    if isinstance(kind, Transducers):
        return kind
    if kind == "ideal":
        return IDEAL
    if kind == "real":
        return REAL
    raise InputError(f"transducers must be one of {', '.join(KINDS)}, got {kind!r}")


def speaker_sos(t: Transducers, fs: float) -> np.ndarray | None:
    """Second-order sections of the loudspeaker response at ``fs`` (None: flat)."""
    parts = []
    if t.highpass_hz is not None:
        if t.highpass_hz >= fs / 2:
            raise InputError(f"highpass_hz {t.highpass_hz} is above fs / 2 = {fs / 2} Hz")
        parts.append(sps.butter(2, t.highpass_hz, btype="highpass", fs=fs, output="sos"))
    if t.lowpass_hz is not None and t.lowpass_hz < fs / 2:
        parts.append(sps.butter(2, t.lowpass_hz, btype="lowpass", fs=fs, output="sos"))
    return np.vstack(parts) if parts else None


def group_delay_s(t: Transducers, fs: float, f_hz: float = 1000.0) -> float:
    """Group delay of the loudspeaker response at ``f_hz``, seconds (0 when flat)."""
    sos = speaker_sos(t, fs)
    if sos is None:
        return 0.0
    total = 0.0
    for sec in sos:
        _, gd = sps.group_delay((sec[:3], sec[3:]), w=[f_hz], fs=fs)
        total += float(gd[0])
    return total / fs


def directivity(p: float, towards: np.ndarray) -> Any:
    """A pyroomacoustics cardioid-family directivity facing ``towards`` (None when omni)."""
    if p >= 1.0:
        return None
    import pyroomacoustics.directivities as prd

    v = np.asarray(towards, dtype=float)
    v = v / np.linalg.norm(v)
    azimuth = float(np.degrees(np.arctan2(v[1], v[0])))
    colatitude = float(np.degrees(np.arccos(np.clip(v[2], -1.0, 1.0))))
    return prd.CardioidFamily(prd.DirectionVector(azimuth, colatitude, degrees=True), p)


def apply(
    t: Transducers, positions: np.ndarray, mics: np.ndarray, fs: int
) -> tuple[np.ndarray, list[Any], Any, int]:
    """Physical emission geometry of loudspeakers at ``positions`` (reference points).

    Returns
    -------
    centres : ndarray, shape (n, 3)
        Acoustic centres, metres.
    speaker_dirs : list
        Per loudspeaker directivity (None: omni).
    mic_dir : list or None
        Microphone directivities (facing +z), or None when omni.
    latency : int
        Output latency in samples.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    if t.ideal:
        return positions, [None] * len(positions), None, 0
    axis = np.asarray(mics, dtype=float).mean(axis=0)[None, :] - positions
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.where(norm > 0, axis / np.where(norm > 0, norm, 1.0), [1.0, 0.0, 0.0])
    centres = positions + t.centre_offset_m * axis
    sdirs = [directivity(t.speaker_p, a) for a in axis]
    mdir = None
    if t.mic_p < 1.0:
        mdir = [directivity(t.mic_p, np.array([0.0, 0.0, 1.0])) for _ in range(len(mics))]
    return centres, sdirs, mdir, round(t.latency_s * fs)


def filtered(t: Transducers, signal: np.ndarray, fs: float) -> np.ndarray:
    """What the loudspeaker radiates when driven by ``signal`` (with a tail of 20 ms)."""
    sos = speaker_sos(t, fs)
    if sos is None:
        return np.asarray(signal, dtype=float)
    x = np.r_[np.asarray(signal, dtype=float), np.zeros(round(0.02 * fs))]
    return sps.sosfilt(sos, x)
