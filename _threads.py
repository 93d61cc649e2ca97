"""Run a block on one BLAS thread: process-wide, nestable and thread-safe.

Two reasons to hold BLAS to one thread:

- **Speed.** The refinement's dense factorizations are small (hundreds of columns); a
  multi-threaded BLAS gains nothing there and, on a loaded machine, busy-waiting threads
  make each SVD tens of times slower.
- **The same numbers wherever a task runs.** A multi-threaded BLAS sums in another order
  than a single-threaded one, so the last bits of a result depend on the thread count.
  :func:`pipeline.engine.map_tasks` runs every task inside :func:`single_thread`, serially
  as on a cluster's workers (whose processes start with one BLAS thread), so a Monte-Carlo
  trial gives the same bits in both.

The BLAS thread count is a setting of the whole process, not of a thread. A plain
``threadpool_limits`` block restores the count it found when it ends, even while another
thread is still inside its own block, which then runs on the restored threads (seen: a
Monte-Carlo on an in-process cluster with two worker threads gave last-bit differences in
1 run of 8). Here the first block to enter sets one thread and the last one to leave
restores the count: while any block runs, every block runs on one thread.
``threadpoolctl`` (a dependency) does the setting; without it this is a no-op.

``threadpoolctl`` lets one thread at a time set OpenBLAS's process-wide count (its
"controlling thread", the first to set it; the others are silently ignored) until that
thread's ``threadpool_limits`` context ends. A block here may end in another thread than
the one it began in, so it releases that control itself, under its lock, around each
change: any thread's first block limits, any thread's last one restores.

The limit applies to the BLAS libraries loaded when the first block begins, so NumPy's
and SciPy's (two separate OpenBLAS builds; SciPy's loads with ``scipy.linalg``) are
loaded first.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["single_thread"]

_lock = threading.Lock()
_depth = 0
_limits: Any = None


def _release() -> None:
    """Let any thread set OpenBLAS's count next (threadpoolctl >= 3.6; before, any could)."""
    from threadpoolctl import OpenBLASController

    clear = getattr(OpenBLASController, "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)


def _limit_blas() -> Any:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency
        return None
    import numpy  # noqa: F401  - both BLAS libraries loaded, so both are limited
    import scipy.linalg  # noqa: F401

    _release()
    limits = threadpool_limits(limits=1, user_api="blas")
    _release()
    return limits


def _restore(limits: Any) -> None:
    _release()
    limits.restore_original_limits()
    _release()


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Hold BLAS to one thread inside the block (in every thread, until the last block ends).

    Nested and concurrent blocks share one limit: only the outermost entry changes the
    setting (one ``threadpoolctl`` call), and the count it found comes back when the last
    block in any thread has ended.
    """
    global _depth, _limits
    with _lock:
        if _depth == 0:
            _limits = _limit_blas()
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                if _limits is not None:
                    _restore(_limits)
                _limits = None
