"""Refinement: bundle adjustment, uncertainty and the Cramér–Rao bound.

- :func:`bundle_adjust` — maximum-likelihood (or robust) TOA / TDOA geometry from any
  starting geometry, with per-node covariances (:class:`Refinement`).
- :func:`crlb` — Cramér–Rao bound for a geometry, noise level and missing-data pattern
  (:class:`CRLB`).
- :func:`ellipsoids` — 1-sigma ellipsoid axes of per-node covariances.
"""

from .bundle import LOSSES, Refinement, bundle_adjust
from .crlb import CRLB, crlb
from .uncertainty import ellipsoids, nees

__all__ = ["CRLB", "LOSSES", "Refinement", "bundle_adjust", "crlb", "ellipsoids", "nees"]
