"""soundgeom detectors: multichannel audio -> arrival-time matrices (seconds).

Detectors know nothing of geometry or files: they take arrays of shape
(channels, samples) and a sample rate, and return times in seconds.

Public API
----------
detect_events(audio, fs, *, max_delay=None) -> Events (unpacks as times, confidence)
detect_events_stream(blocks, fs, ...) / StreamingDetector: the same, block by block
detect_known(audio, fs, signal, starts_s) -> (m, n) times of flight in seconds
gcc_phat(x, y, fs, *, max_delay=None, interp="bandlimited") -> (delay_s, peak)
pairwise_tdoa, triplet_consistency, solve_pairwise: GCC-PHAT over channel pairs
detect_onsets, OnsetParams, associate: the stages of detect_events
DetectorError (ValueError); DetectorWarning (UserWarning): ClippingWarning, PolarityWarning,
DuplicateChannelWarning
"""

from ._validate import (
    ClippingWarning,
    DetectorError,
    DetectorWarning,
    DuplicateChannelWarning,
    PolarityWarning,
    SilentChannelError,
)
from .associate import Associator, associate
from .gcc import gcc_phat, pairwise_tdoa, solve_pairwise, triplet_consistency
from .known import Known, detect_known
from .onset import OnsetParams, aic_pick, detect_onsets
from .stream import Events, StreamingDetector, detect_events, detect_events_stream

__all__ = [
    "Associator",
    "ClippingWarning",
    "DetectorError",
    "DetectorWarning",
    "DuplicateChannelWarning",
    "Events",
    "Known",
    "OnsetParams",
    "PolarityWarning",
    "SilentChannelError",
    "StreamingDetector",
    "aic_pick",
    "associate",
    "detect_events",
    "detect_events_stream",
    "detect_known",
    "detect_onsets",
    "gcc_phat",
    "pairwise_tdoa",
    "solve_pairwise",
    "triplet_consistency",
]
