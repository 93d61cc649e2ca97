"""One robust estimator for every measurement model (TOA, TDOA, and models to come).

The PoseLib / RansacLib pattern: the estimator (:func:`robust_calibrate`) owns sampling,
scoring, local optimisation, the noise scale, the two-level (entry and node) inlier
decision, covariances and flags; a *model* (:class:`NodeModel` subclass) owns what is
specific to the measurements: the minimal problems it can solve (:class:`MinimalProblem`,
one solver file per problem), residuals, extension of a partial solution and refinement.

- :mod:`.model` — :class:`MinimalProblem`, :class:`Hypothesis`, :class:`NodeModel`.
- :mod:`.sampler` — :class:`BlockSampler`: complete sub-blocks of a sparse pattern.
- :mod:`.scoring` — MSAC cost, the noise scale, entry / node classification, flags.
- :mod:`.estimator` — :func:`robust_calibrate`.
"""

from .estimator import Options, robust_calibrate
from .model import Hypothesis, MinimalProblem, NodeModel
from .sampler import BlockSampler

__all__ = [
    "BlockSampler",
    "Hypothesis",
    "MinimalProblem",
    "NodeModel",
    "Options",
    "robust_calibrate",
]
