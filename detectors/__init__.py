"""soundgeom detectors: multichannel audio -> arrival-time matrices (seconds).

Detectors know nothing of geometry or files: they take arrays of shape
(channels, samples) and a sample rate, and return times in seconds.
"""

__all__: list[str] = []
