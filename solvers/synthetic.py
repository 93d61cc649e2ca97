"""Seeded synthetic geometry and measurement matrices (no audio), for tests and experiments.

The setups follow the papers' simulations; every function takes a seed or a
``numpy.random.Generator`` so results are reproducible.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .geometry import Geometry

__all__ = ["lower_dim_scene", "rng_from", "tdoa_matrix", "toa_matrix"]


def rng_from(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A Generator from a seed (or the Generator itself)."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def lower_dim_scene(m: int, n: int, p: int, seed: int | np.random.Generator | None = 0) -> Geometry:
    """Receivers in a p-D subspace and senders in p+1 dimensions, as in the TOA paper §4.

    Receivers are uniform in the unit cube of the subspace centred at the origin (last
    coordinate 0); each sender has its distance from the origin drawn from
    ``U(0.1 sqrt(p), sqrt(p))`` and its direction uniform on the sphere in ``p + 1``
    dimensions.

    Parameters
    ----------
    m, n : int
        Number of receivers and senders.
    p : int
        Receiver subspace dimension (>= 1).
    seed : int or Generator, optional
        Randomness.

    Returns
    -------
    Geometry
        receivers (m, p+1) and senders (n, p+1) in metres, tagged ``receiver_dim=p``.

    Examples
    --------
    >>> g = lower_dim_scene(6, 3, 2, seed=1)
    >>> g.receivers.shape, g.senders.shape, float(abs(g.receivers[:, 2]).max())
    ((6, 3), (3, 3), 0.0)
    """
    if p < 1 or m < 1 or n < 1:
        raise InputError(f"need m, n >= 1 and p >= 1, got m={m}, n={n}, p={p}")
    rng = rng_from(seed)
    r = np.zeros((m, p + 1))
    r[:, :p] = rng.uniform(-0.5, 0.5, size=(m, p))
    direction = rng.normal(size=(n, p + 1))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = rng.uniform(0.1 * np.sqrt(p), np.sqrt(p), size=n)
    s = direction * radius[:, None]
    return Geometry(receivers=r, senders=s, receiver_dim=p, metadata={"scene": "lower_dim"})


def toa_matrix(
    g: Geometry, *, sigma: float = 0.0, seed: int | np.random.Generator | None = None
) -> np.ndarray:
    """Distances ``||r_i - s_j||`` plus i.i.d. Gaussian noise of std ``sigma`` (metres).

    Returns
    -------
    ndarray, shape (m, n)
    """
    D = g.distances()
    if sigma:
        D = D + sigma * rng_from(seed).normal(size=D.shape)
    return D


def tdoa_matrix(
    g: Geometry, *, sigma: float = 0.0, seed: int | np.random.Generator | None = None
) -> np.ndarray:
    """``||r_i - s_j|| + o_j`` plus i.i.d. Gaussian noise of std ``sigma`` (metres).

    Returns
    -------
    ndarray, shape (m, n)
    """
    Z = g.tdoa()
    if sigma:
        Z = Z + sigma * rng_from(seed).normal(size=Z.shape)
    return Z
