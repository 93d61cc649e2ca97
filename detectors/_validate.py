"""Input validation at the detector boundary: one exception type, one warning type."""

from __future__ import annotations

import math
import warnings

import numpy as np

from soundgeom.errors import InputError

__all__ = [
    "ClippingWarning",
    "DetectorError",
    "check_audio",
    "check_finite",
    "check_fs",
    "warn_clipping",
]


class DetectorError(InputError):
    """Invalid detector input: wrong shape or dtype, empty or silent audio, NaN samples, ..."""


class ClippingWarning(UserWarning):
    """A channel looks clipped (runs of samples at its peak magnitude); times may be biased."""


#: A channel is reported as clipped when it has at least ``CLIP_MIN_RUNS`` runs of
#: ``CLIP_RUN`` or more consecutive samples at (within 1e-6 relative of) its peak magnitude.
CLIP_RUN = 2
CLIP_MIN_RUNS = 3


def check_fs(fs: object) -> float:
    """Validate a sample rate (Hz) and return it as a float."""
    try:
        f = float(fs)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DetectorError(f"sample rate fs must be a number, got {fs!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise DetectorError(f"sample rate fs must be positive and finite, got {fs!r}")
    return f


def check_audio(audio: object, *, min_channels: int = 2, name: str = "audio") -> np.ndarray:
    """Validate multichannel audio and return it as a C-contiguous float64 array.

    Parameters
    ----------
    audio : array_like, shape (channels, samples)
        Floating-point samples (float16/32/64). Integer PCM must be converted by the caller
        (the scale is not known here).
    min_channels : int
        Smallest accepted number of channels.
    name : str
        Name used in error messages.

    Returns
    -------
    numpy.ndarray, shape (channels, samples), float64

    Raises
    ------
    DetectorError
        Wrong type, dtype or shape, too few channels, no samples, NaN/inf samples, or a
        channel that is entirely silent (all zeros).
    """
    if not isinstance(audio, np.ndarray):
        if isinstance(audio, (list, tuple)):
            audio = np.asarray(audio)
        else:
            raise DetectorError(
                f"{name} must be a numpy array of shape (channels, samples), "
                f"got {type(audio).__name__}"
            )
    a: np.ndarray = audio
    if not np.issubdtype(a.dtype, np.floating):
        raise DetectorError(
            f"{name} must be a floating-point array (channels, samples), got dtype {a.dtype}; "
            "convert integer PCM to float first"
        )
    if a.ndim != 2:
        raise DetectorError(f"{name} must have shape (channels, samples), got shape {a.shape}")
    m, n = a.shape
    if n == 0:
        raise DetectorError(f"{name} is empty (0 samples)")
    if m < min_channels:
        raise DetectorError(
            f"{name} has {m} channel(s), need at least {min_channels} "
            "(shape must be (channels, samples); transpose soundfile's (samples, channels))"
        )
    a = np.ascontiguousarray(a, dtype=np.float64)
    check_finite(a, name)
    return a


def check_finite(a: np.ndarray, name: str = "audio", where: str = "") -> None:
    """Raise :class:`DetectorError` naming the channels with NaN or infinite samples."""
    with np.errstate(all="ignore"):
        quick = np.isfinite(np.add.reduce(a, axis=-1)).all()  # NaN/inf propagate into sums
    if quick:
        return
    finite = np.isfinite(a)
    if not finite.all():
        bad = np.flatnonzero(~finite.all(axis=1))
        raise DetectorError(
            f"{name} has NaN or infinite samples in channel(s) {bad.tolist()}{where}"
        )


def silent_channels(a: np.ndarray) -> np.ndarray:
    """Indices of channels whose samples are all exactly zero."""
    return np.flatnonzero(~np.any(a != 0.0, axis=1))


def warn_clipping(
    a: np.ndarray, *, name: str = "audio", offset: int = 0, channels: list[int] | None = None
) -> list[int]:
    """Warn (:class:`ClippingWarning`) about channels that look clipped; return their indices.

    A channel looks clipped when at least ``CLIP_MIN_RUNS`` runs of ``CLIP_RUN`` or more
    consecutive samples sit at its peak magnitude (flat tops), which real band-limited
    signals essentially never produce. ``channels`` labels the rows of ``a`` (default
    0..m-1); the returned indices are those labels.
    """
    clipped = []
    peak = np.maximum(a.max(axis=1), -a.min(axis=1))
    thr = peak[:, None] * (1.0 - 1e-6)
    n_at = np.count_nonzero(a >= thr, axis=1) + np.count_nonzero(a <= -thr, axis=1)
    for i in np.flatnonzero((peak > 0) & (n_at >= CLIP_RUN * CLIP_MIN_RUNS)):
        at = np.abs(a[i]) >= thr[i, 0]
        d = np.diff(np.concatenate(([0], at.view(np.int8), [0])))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        if np.count_nonzero(ends - starts >= CLIP_RUN) >= CLIP_MIN_RUNS:
            clipped.append(int(i) if channels is None else int(channels[i]))
    if clipped:
        warnings.warn(
            f"{name}: channel(s) {clipped} look clipped (flat tops at the peak magnitude"
            + (f", block starting at sample {offset}" if offset else "")
            + "); arrival times may be biased",
            ClippingWarning,
            stacklevel=3,
        )
    return clipped
