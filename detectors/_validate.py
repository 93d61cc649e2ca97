"""Input validation at the detector boundary: one exception type, one warning type."""

from __future__ import annotations

import math
import warnings

import numpy as np

from soundgeom.errors import InputError

__all__ = [
    "ClippingWarning",
    "DetectorError",
    "DetectorWarning",
    "DuplicateChannelWarning",
    "PolarityWarning",
    "SilentChannelError",
    "check_audio",
    "check_finite",
    "check_fs",
    "update_identical",
    "warn_clipping",
    "warn_duplicates",
    "warn_polarity",
]


class DetectorError(InputError):
    """Invalid detector input: wrong shape or dtype, empty or silent audio, NaN samples, ..."""


class SilentChannelError(DetectorError):
    """Some channels are silent (all samples zero); ``channels`` lists their indices."""

    def __init__(self, channels: list[int]):
        super().__init__(f"channel(s) {channels} are silent (all samples zero)")
        self.channels = channels


class DetectorWarning(UserWarning):
    """Base of the detectors' warnings about the audio (the pipeline reports them by name)."""


class ClippingWarning(DetectorWarning):
    """A channel looks clipped (runs of samples at its peak magnitude); times may be biased."""


class DuplicateChannelWarning(DetectorWarning):
    """Channels that carry identical audio (a duplicated or mis-routed channel).

    ``groups`` lists each set of identical channels (indices, ascending); at most one
    channel of a group can be the microphone it claims to be.
    """

    def __init__(self, message: str, groups: list[list[int]]):
        super().__init__(message)
        self.groups = groups


class PolarityWarning(DetectorWarning):
    """Channels whose sounds arrive with inverted polarity (a miswired microphone).

    The delays are measured with the polarity corrected, so the times stay right;
    ``channels`` lists the channel indices (rows of the audio), ``events`` how many of the
    events each was inverted in, ``of`` in how many it was observed.
    """

    def __init__(self, message: str, channels: list[int], events: list[int], of: list[int]):
        super().__init__(message)
        self.channels, self.events, self.of = channels, events, of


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


def check_audio(
    audio: object, *, min_channels: int = 2, name: str = "audio", finite: bool = True
) -> np.ndarray:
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
    finite : bool
        Check for NaN/inf samples here (``False`` when the caller checks every sample
        itself, as the streaming detector does block by block).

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
    if finite:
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


#: A channel whose peak is fewer than this many quantisation steps is quantised coarsely
#: (very quiet fixed-point audio): its flat tops are quantisation steps, not clipping.
CLIP_MIN_LEVELS = 64


def _coarse(x: np.ndarray) -> bool:
    """Whether the peak of ``x`` is fewer than ``CLIP_MIN_LEVELS`` of its smallest steps."""
    u = np.unique(np.abs(x))
    if u.size < 2:
        return True
    return bool(u[-1] < CLIP_MIN_LEVELS * np.diff(u).min())


def warn_clipping(
    a: np.ndarray, *, name: str = "audio", offset: int = 0, channels: list[int] | None = None
) -> list[int]:
    """Warn (:class:`ClippingWarning`) about channels that look clipped; return their indices.

    A channel looks clipped when at least ``CLIP_MIN_RUNS`` runs of ``CLIP_RUN`` or more
    consecutive samples sit at its peak magnitude (flat tops), which real band-limited
    signals essentially never produce — unless the audio is so quiet that its fixed-point
    steps are coarse (a peak of fewer than ``CLIP_MIN_LEVELS`` steps). ``channels`` labels
    the rows of ``a`` (default 0..m-1); the returned indices are those labels.
    """
    clipped = []
    peak = np.maximum(a.max(axis=1), -a.min(axis=1))
    thr = peak[:, None] * (1.0 - 1e-6)
    n_at = np.count_nonzero(a >= thr, axis=1) + np.count_nonzero(a <= -thr, axis=1)
    for i in np.flatnonzero((peak > 0) & (n_at >= CLIP_RUN * CLIP_MIN_RUNS)):
        at = np.abs(a[i]) >= thr[i, 0]
        d = np.diff(np.concatenate(([0], at.view(np.int8), [0])))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        if np.count_nonzero(ends - starts >= CLIP_RUN) >= CLIP_MIN_RUNS and not _coarse(a[i]):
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


def warn_polarity(inverted: np.ndarray, observed: np.ndarray) -> list[int]:
    """Warn (:class:`PolarityWarning`) about channels inverted in most of their events.

    Parameters
    ----------
    inverted, observed : ndarray of bool, shape (m, n)
        Per channel and event: polarity found inverted; arrival time measured.

    Returns
    -------
    list of int
        The channels reported.
    """
    k = inverted.sum(axis=1)
    of = observed.sum(axis=1)
    # only channels seen in at least half the events: a dead channel's stray picks say nothing
    bad = [int(i) for i in np.flatnonzero((k >= 2) & (2 * k > of) & (2 * of >= observed.shape[1]))]
    if bad:
        warnings.warn(
            PolarityWarning(
                f"channel(s) {bad} arrive with inverted polarity (a swapped microphone "
                "cable?); their delays were measured with the polarity corrected",
                bad,
                [int(k[i]) for i in bad],
                [int(of[i]) for i in bad],
            ),
            stacklevel=3,
        )
    return bad


def update_identical(
    same: np.ndarray, b: np.ndarray, hi: np.ndarray | None = None, lo: np.ndarray | None = None
) -> None:
    """Clear the pairs of ``same`` (m, m) whose channels differ anywhere in block ``b`` (m, k).

    A cheap screen on each channel's extremes first (``hi``, ``lo``: the per-channel
    maxima and minima of ``b`` when the caller has them); the exact sample comparison runs
    only for pairs whose extremes agree (nearly never for real microphones).
    """
    if not same.any() or not b.shape[1]:
        return
    if hi is None or lo is None:
        hi, lo = b.max(axis=1), b.min(axis=1)
    same &= (hi[:, None] == hi[None, :]) & (lo[:, None] == lo[None, :])
    for i, j in zip(*np.nonzero(np.triu(same)), strict=True):
        if not np.array_equal(b[i], b[j]):
            same[i, j] = same[j, i] = False


def warn_duplicates(same: np.ndarray) -> list[list[int]]:
    """Warn (:class:`DuplicateChannelWarning`) about groups of identical channels.

    Parameters
    ----------
    same : ndarray of bool, shape (m, m)
        True where two (non-silent) channels were sample for sample identical throughout.

    Returns
    -------
    list of list of int
        The groups reported.
    """
    groups: list[list[int]] = []
    seen: set[int] = set()
    for i in range(same.shape[0]):
        if i in seen:
            continue
        g = [i, *(int(j) for j in np.flatnonzero(same[i]) if j > i)]
        if len(g) > 1:
            groups.append(g)
            seen.update(g)
    if groups:
        warnings.warn(
            DuplicateChannelWarning(
                "identical channels "
                + ", ".join(str(g) for g in groups)
                + " (a duplicated or mis-routed channel?)",
                groups,
            ),
            stacklevel=3,
        )
    return groups
