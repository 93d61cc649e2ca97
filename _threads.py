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

Set it from the process's main thread: once the main thread has set OpenBLAS's count,
a count set from another thread is ignored (seen with OpenBLAS 0.3.30 and 0.3.31, the
ones NumPy and SciPy bundle), so a block entered first in a worker thread may leave BLAS
as it was. :func:`pipeline.engine.map_tasks` therefore holds the limit in the caller's
thread while an in-process cluster's threads run its tasks.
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


def _limit_blas() -> Any:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency
        return None
    return threadpool_limits(limits=1, user_api="blas")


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
                    _limits.restore_original_limits()
                _limits = None
