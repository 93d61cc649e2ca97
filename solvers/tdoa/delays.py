"""TDOA with a constant delay per receiver: ``z_ij = ||r_i - s_j|| + d_i + o_j``.

A microphone channel can add its own constant delay to every arrival it records: a
converter or filter latency of that channel, or an acoustic centre that is not where the
capsule's position is taken (the wavefront reaches the membrane a little later). Times the
speed of sound it is a length ``d_i``, one per receiver. The sender offsets ``o_j`` absorb
any delay common to every receiver, so one gauge is needed: ``d_0 = 0`` (receiver 0 is the
reference, as the asynchronous-device model's reference device).

This is the asynchronous-device model of :mod:`soundgeom.solvers.tdoa.devices` with one
device per receiver and no drift (``z_ij = ||r_i - s_j|| + o_j + u_d``), so it is not a
second optimizer: :class:`DelayTdoaModel` is :class:`~.devices.AsyncTdoaModel` with
``devices = arange(m)``, started from zero delays (they are small: millimetres to
centimetres, where the device clocks of that model may be seconds apart, hence its coarse
clock search and restarts, not needed here), and whose result carries the delays as
``receiver_delays_m`` / ``receiver_delays_std_m`` instead of device clocks.

Identifiability: a delay is a constant added to a receiver's row. Positions cannot absorb
it when the senders surround the receivers (or lie in several directions not on one cone,
in the far field): then ``d_i`` is determined. Senders all on one side (or all directions
on one cone about an axis ``a``) make ``d_i`` equivalent to a move of receiver ``i`` along
``a``: the information is singular and the fit gains only noise, which the information
criterion of :func:`soundgeom.solvers.calibrate` (``receiver_delays="auto"``) does not pay
``m - 1`` parameters for.

Measured (``docs/real-sets.md``): the Pyramic array (48 MEMS microphones, senders in all
azimuths at three elevations) has delays of up to 4 mm on a few channels (microphones 4,
5, 33); with them the calibration is 0.5 mm RMS from the published one (2.3 mm without).
"""

from __future__ import annotations

import numpy as np

from ..robust import Hypothesis
from .devices import AsyncTdoaModel

__all__ = ["DelayTdoaModel"]


class DelayTdoaModel(AsyncTdoaModel):
    """``z_ij = ||r_i - s_j|| + d_i + o_j`` with ``d_0 = 0`` (metres).

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA matrix, metres (NaN missing).
    dim : int
        Dimension of the space.
    receiver_dim : int or None
        ``dim - 1`` for coplanar receivers.
    d0 : ndarray, shape (m,), optional
        Starting delays, metres (default zeros; entry 0 is the gauge and stays 0).
    """

    name = "tdoa-delays"

    def __init__(
        self, Z: np.ndarray, dim: int, receiver_dim: int | None, d0: np.ndarray | None = None
    ) -> None:
        m = np.asarray(Z).shape[0]
        u0 = np.zeros(m) if d0 is None else np.array(d0, dtype=float).reshape(m)
        u0[0] = 0.0
        super().__init__(Z, dim, receiver_dim, np.arange(m), False, u0, np.zeros(m))

    @property
    def receiver_unknowns(self) -> int:
        """Position and delay of one receiver."""
        return super().receiver_unknowns + 1

    def covariances(self, h: Hypothesis, inliers: np.ndarray, noise: float):
        """Node covariances with the delays as nuisance parameters (the device model's);
        the delays' 1-sigma for :meth:`extra_fields` (NaN for receivers left out)."""
        out = super().covariances(h, inliers, noise)
        self._delay_std = self._dev_std[0]  # device k = receiver k; 0 for the reference
        return out

    def extra_fields(self, h: Hypothesis, inliers: np.ndarray, noise: float) -> dict:
        """The delays (metres, receiver 0 the reference) and their 1-sigma."""
        sd = getattr(self, "_delay_std", np.full(self.m, np.nan))
        return {"receiver_delays_m": h.u.copy(), "receiver_delays_std_m": sd}
