"""Association of per-channel onsets into sound events.

A sound event (a clap) reaches every microphone within the largest inter-microphone delay
``D`` (array aperture / speed of sound, or a user bound). Events are formed in
chronological order from the earliest unassigned onset ``t0`` (the seed):

1. take, per channel, the onsets in ``[t0, t0 + D]``; if fewer than ``min_channels``
   channels have one, the seed is spurious and is dropped;
2. re-centre on the median ``t_med`` of those onsets and take, per channel, the onset in
   ``[t_med - D, t_med + D]`` closest to ``t_med`` (channels without one are missing);
3. the chosen onsets leave the pool; the others stay and may seed later events.

A decision only needs the onsets up to ``t0 + 2 D``, so the same procedure runs
incrementally on a stream (:class:`Associator`) and gives the same events as on a whole
recording (:func:`associate`).
"""

from __future__ import annotations

import bisect
import statistics

import numpy as np

from ._validate import DetectorError

__all__ = ["Associator", "associate"]


class Associator:
    """Incremental onset-to-event association (times in any one unit, e.g. samples).

    Parameters
    ----------
    m : int
        Number of channels.
    max_delay : float
        Largest inter-channel delay ``D`` (same unit as the onsets).
    min_channels : int
        Fewest channels an event needs.
    """

    def __init__(self, m: int, max_delay: float, min_channels: int):
        if not max_delay > 0:
            raise DetectorError(f"max_delay must be positive, got {max_delay}")
        if not 1 <= min_channels <= m:
            raise DetectorError(f"min_channels must be in 1..{m}, got {min_channels}")
        self.m = m
        self.D = float(max_delay)
        self.min_channels = int(min_channels)
        self.pool: list[tuple[float, int, float]] = []  # (time, channel, strength), sorted
        self.dropped = 0

    def add(self, t: float, ch: int, strength: float = 0.0) -> None:
        """Add one onset of channel ``ch`` at time ``t``."""
        bisect.insort(self.pool, (float(t), int(ch), float(strength)))

    @property
    def earliest(self) -> float:
        return self.pool[0][0] if self.pool else np.inf

    def pop_ready(self, horizon: float) -> list[dict[int, tuple[float, float]]]:
        """Events whose decision only involves onsets before ``horizon``.

        ``horizon`` is the earliest time at which an onset may still be added.

        Returns
        -------
        list of dict channel -> (time, strength), chronological.
        """
        out = []
        D = self.D
        while self.pool and self.pool[0][0] + 2 * D < horizon:
            t0 = self.pool[0][0]
            hi = bisect.bisect_right(self.pool, (t0 + D, self.m, np.inf))
            first: dict[int, float] = {}
            for t, c, _ in self.pool[:hi]:
                first.setdefault(c, t)
            if len(first) < self.min_channels:
                self.pool.pop(0)
                self.dropped += 1
                continue
            t_med = statistics.median(first.values())
            hi = bisect.bisect_right(self.pool, (t_med + D, self.m, np.inf))
            best: dict[int, int] = {}
            for j in range(hi):
                t, c, _ = self.pool[j]
                if t < t_med - D:
                    continue
                if c not in best or abs(t - t_med) < abs(self.pool[best[c]][0] - t_med):
                    best[c] = j
            ev = {c: (self.pool[j][0], self.pool[j][2]) for c, j in best.items()}
            for j in sorted(best.values(), reverse=True):
                self.pool.pop(j)
            out.append(ev)
        return out


def associate(
    onsets: list[np.ndarray], max_delay: float, *, min_channels: int | None = None
) -> np.ndarray:
    """Group per-channel onset times into events.

    Parameters
    ----------
    onsets : list of m 1-D arrays
        Onset times of each channel (seconds, or any unit shared with ``max_delay``).
    max_delay : float
        Largest inter-channel delay of one event (same unit).
    min_channels : int, optional
        Fewest channels an event needs (default ``max(2, ceil(m / 2))``).

    Returns
    -------
    ndarray, shape (m, n)
        Onset time of each event on each channel, NaN where missing; events (columns) in
        chronological order of their median time.
    """
    m = len(onsets)
    if m < 1:
        raise DetectorError("onsets must list at least one channel")
    mc = max(2, -(-m // 2)) if min_channels is None else min_channels
    a = Associator(m, max_delay, min(mc, m))
    for c, ts in enumerate(onsets):
        ts = np.asarray(ts, dtype=float)
        if ts.ndim != 1 or not np.all(np.isfinite(ts)):
            raise DetectorError(f"onsets[{c}] must be a 1-D array of finite times")
        for t in ts:
            a.add(t, c)
    events = a.pop_ready(np.inf)
    out = np.full((m, len(events)), np.nan)
    for j, ev in enumerate(events):
        for c, (t, _) in ev.items():
            out[c, j] = t
    if out.shape[1]:
        out = out[:, np.argsort(np.nanmedian(out, axis=0), kind="stable")]
    return out
