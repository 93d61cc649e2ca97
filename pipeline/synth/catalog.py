"""Names and defaults of the synthetic scenarios (light: no simulator import)."""

from __future__ import annotations

from typing import Any

SCENARIOS = ("table", "claps", "chirps", "talker", "music")
DEFAULTS: dict[str, Any] = {"fs": 48000, "rt60": 0.3, "snr_db": 30.0}
LAYOUTS = ("random", "experiment1", "experiment2", "linear", "planar")
HELP = {
    "table": "7 microphones on a table plane, 4 speakers on one sound card (TOA)",
    "claps": "8 non-planar microphones, 30 hand claps at 1-2 m over 20 s (TDOA; --mics, --claps)",
    "chirps": "12 microphones over 4 x 4.6 x 1.5 m, a moving speaker emitting chirps (TDOA)",
    "talker": "the claps microphones, a person walking around them talking (speech-like, "
    "20 s; ambient TDOA)",
    "music": "the chirps microphones, a loudspeaker carried through them playing music-like "
    "sound (20 s; ambient TDOA)",
}
