"""First module of the fork server that :func:`pipeline.engine.cluster` starts.

The server imports its modules once and forks every local worker from that state, so the
settings that only count before the libraries load are made here, before NumPy loads:
:data:`pipeline.engine.WORKER_ENV` (one BLAS thread, matplotlib's Agg backend).
"""

import os

from .engine import WORKER_ENV  # (imports neither NumPy nor Dask)

os.environ.update(WORKER_ENV)
