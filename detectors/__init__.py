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
tdoa_frames(audio, fs, *, frame_s, hop_s, max_delay, peaks=K, reference=None) -> TDOAFrames:
    the K strongest GCC-PHAT delays per frame and pair (continuous sound, block-wise)
ambient_tdoa(audio, fs, *, max_delay, ...) -> AmbientTDOA (unpacks as Z, confidence):
    delay tracks of a moving source of continuous sound, frames selected along its path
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
from .ambient import AmbientTDOA, ambient_tdoa
from .associate import Associator, associate
from .frames import TDOAFrames, tdoa_frames
from .gcc import gcc_phat, pairwise_tdoa, solve_pairwise, triplet_consistency
from .known import Known, detect_known
from .onset import OnsetParams, aic_pick, detect_onsets
from .stream import Events, StreamingDetector, detect_events, detect_events_stream

__all__ = [
    "AmbientTDOA",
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
    "TDOAFrames",
    "aic_pick",
    "ambient_tdoa",
    "associate",
    "detect_events",
    "detect_events_stream",
    "detect_known",
    "detect_onsets",
    "gcc_phat",
    "pairwise_tdoa",
    "solve_pairwise",
    "tdoa_frames",
    "triplet_consistency",
]
