"""Run small dense linear algebra on one BLAS thread.

The refinement's dense factorizations are small (hundreds of columns); a multi-threaded
BLAS gains nothing there and, on a loaded machine, busy-waiting threads make each SVD
tens of times slower. ``threadpoolctl`` (present with scikit-learn / librosa) is used
when installed; otherwise this is a no-op.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Limit BLAS to one thread inside the block (no-op without threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
