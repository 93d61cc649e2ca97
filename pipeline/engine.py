"""Where independent tasks run: in this process, or on a Dask distributed cluster.

One mechanism for everything that fans out — ``soundgeom batch`` (one task per recording
folder) and the Monte-Carlo reproductions (one task per trial or per cell of trials):

- :func:`cluster` opens a :class:`distributed.Client` on a new ``LocalCluster`` (``workers``
  processes, one thread each, forked from a fork server that has imported the tasks'
  modules) or on a running scheduler (``scheduler="tcp://host:8786"``), or yields None
  (serial) when given neither;
- :func:`map_tasks` maps a function over arguments on that client, or serially when the
  client is None, with a progress bar over completed tasks; results come back in input
  order;
- :func:`map_seeds` does the same for seeded trials: task ``k`` gets the ``k``-th child of
  ``numpy.random.SeedSequence(seed)``, so a run gives the same numbers serially and on
  any number of workers, and a reduced run repeats the first tasks of the full one.

Every task runs on one BLAS thread, serially as on a worker (:func:`soundgeom._threads.
single_thread`): a multi-threaded BLAS sums in another order, so without this a trial's
last bits would depend on where it ran.

Functions sent to a cluster must be importable module-level functions (worker processes
import ``soundgeom`` themselves).
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

from soundgeom._threads import single_thread
from soundgeom.errors import InputError, MissingDependencyError

from .progress import progress

__all__ = ["WORKER_ENV", "cluster", "default_workers", "map_seeds", "map_tasks"]

R = TypeVar("R")


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - a dependency of soundgeom
        raise MissingDependencyError(
            "running on a cluster needs Dask distributed: pip install distributed"
        ) from exc
    return distributed


#: Environment of every worker process: one BLAS / OpenMP thread (the workers are the
#: parallelism) and matplotlib's non-interactive backend.
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MPLBACKEND": "Agg",
}


#: Dask settings of the local cluster: its event loops' periodic checks (loop latency
#: every 20 ms, system metrics every 0.5 s, memory every 0.1 s by default: for the
#: dashboard, spilling and memory limits) once a second. They run in this process
#: (scheduler, nannies) and in each worker beside its task; measured on 2 loaded cores
#: during a task of 4 s CPU: this process 0.8-1.1 s CPU with the defaults, 0.15-0.3 s
#: so; the worker's other threads 14-19 % of the task's CPU, 9-16 % so.
LOCAL_CONFIG = {
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.nanny.memory.monitor-interval": "1s",
}


@contextlib.contextmanager
def cluster(
    workers: int | None = None, scheduler: str | None = None, *, warm: Sequence[str] = ()
) -> Iterator[Any]:
    """A Dask client for the duration of the block, or None to run serially.

    Parameters
    ----------
    workers : int, optional
        Start a ``LocalCluster`` of this many worker processes, one thread each (BLAS
        limited to one thread per worker, :data:`WORKER_ENV`), closed at the end of the
        block.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``); its workers must be able to
        import ``soundgeom``. Not together with ``workers``.
    warm : sequence of str
        Modules the local workers import before their first task (the modules of the
        tasks' functions): see Notes.

    Yields
    ------
    distributed.Client or None
        None when neither is given.

    Raises
    ------
    InputError
        ``workers`` < 1, or both arguments given.

    Notes
    -----
    Where the platform has one (Linux, macOS), the local workers are forked from
    multiprocessing's fork server, started first: it imports ``distributed`` and ``warm``
    once, while this process imports ``distributed`` and starts the scheduler, and the
    workers start with them already imported (instead of each spawned interpreter
    importing them again); a forked worker also exits without the interpreter's
    finalization, so closing does not wait for it. The fork server stays (idle) until
    this process exits and serves every later cluster of this process; ``warm`` counts
    when it starts.
    """
    if workers is not None and scheduler is not None:
        raise InputError("give either a number of workers or a scheduler address, not both")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers):
        raise InputError(f"the number of workers must be an integer, got {workers!r}")
    if workers is not None and workers < 1:
        raise InputError(f"the number of workers must be >= 1, got {workers}")
    if workers is None and scheduler is None:
        yield None
        return
    distributed = _distributed()  # (first: no fork server left behind without Dask)
    method = _fork_server(warm) if scheduler is None else None
    with _own_logs():
        if scheduler is not None:
            try:
                client = distributed.Client(scheduler, timeout="10s")
            except OSError as exc:
                msg = f"cannot reach the Dask scheduler at {scheduler}: {exc}"
                raise InputError(msg) from None
            with client:
                yield client
            return
        import dask

        # (for the whole block: a worker that dies is restarted the same way)
        with (
            dask.config.set({**LOCAL_CONFIG, "distributed.worker.multiprocessing-method": method}),
            distributed.LocalCluster(
                n_workers=int(workers),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,  # no web dashboard (needs bokeh; nothing reads it)
                env=WORKER_ENV,
            ) as lc,
            distributed.Client(lc) as client,
        ):
            yield client


def _fork_server(warm: Sequence[str]) -> str:
    """Start multiprocessing's fork server with ``warm`` imported; the start method to use.

    Returns immediately: the server imports its modules in its own process (while the
    caller goes on); the first worker forked from it waits for them. ``"spawn"`` where
    there is no fork server (Windows).
    """
    import multiprocessing
    from multiprocessing import forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return "spawn"
    # the first module sets WORKER_ENV before anything imports NumPy. Not "__main__":
    # depending on the Python version the server ignores it or imports it first (a
    # user's script loading NumPy before WORKER_ENV is set, its top level run there)
    preload = ["soundgeom.pipeline._forkserver", "distributed", *warm]
    multiprocessing.get_context("forkserver").set_forkserver_preload(preload)
    forkserver.ensure_running()
    return "forkserver"


@contextlib.contextmanager
def _own_logs() -> Iterator[None]:
    """Keep Dask's log records (its own handlers show warnings) out of soundgeom's output."""
    logger = logging.getLogger("distributed")
    old = logger.propagate
    logger.propagate = False
    try:
        yield
    finally:
        logger.propagate = old


def map_tasks(
    fn: Callable[..., R],
    *iterables: Iterable[Any],
    client: Any = None,
    desc: str = "",
    errors: str = "raise",
) -> list[R]:
    """``[fn(*args) for args in zip(*iterables)]``, on ``client`` or serially.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled to the workers).
    *iterables
        Its arguments, one iterable per parameter, as for :func:`map`.
    client : distributed.Client, optional
        Run the tasks there; serially in this process when None.
    desc : str
        Label of the progress bar (over completed tasks).
    errors : {"raise", "return"}
        What a failing task gives: its exception is raised (the other tasks are cancelled),
        or returned in its place in the result list.

    Returns
    -------
    list
        The results, in the order of the arguments.

    Notes
    -----
    The tasks run on one BLAS thread, serially as on the workers, so a task gives the
    same bits wherever it runs (:mod:`soundgeom._threads`).
    """
    if errors not in ("raise", "return"):
        raise InputError(f"errors must be 'raise' or 'return', got {errors!r}")
    calls = list(zip(*iterables))
    # One BLAS thread from here, in the caller's thread as well as inside each task: an
    # in-process cluster's worker threads then share one limit that lasts until the map
    # has ended, whichever of its tasks ends last.
    with single_thread():
        if client is None:
            return _serial(fn, calls, desc, errors)
        return _distributed_map(fn, calls, client, desc, errors)


def _serial(fn: Callable[..., R], calls: list[tuple], desc: str, errors: str) -> list[Any]:
    out: list[Any] = [None] * len(calls)
    for k in progress(range(len(calls)), desc=desc, total=len(calls)):
        try:
            out[k] = fn(*calls[k])
        except Exception as exc:
            if errors == "raise":
                raise
            out[k] = exc
    return out


def _distributed_map(
    fn: Callable[..., R], calls: list[tuple], client: Any, desc: str, errors: str
) -> list[Any]:
    out: list[Any] = [None] * len(calls)
    distributed = _distributed()
    columns = [[fn] * len(calls), *[list(c) for c in zip(*calls)]]
    # keys named after the task's function, not the wrapper (the dashboard shows them)
    name = getattr(fn, "__name__", "task")
    keys = [f"{name}-{uuid.uuid4().hex}" for _ in calls]
    futures = client.map(_one_thread, *columns, key=keys, pure=False) if calls else []
    index = {f.key: k for k, f in enumerate(futures)}
    try:
        done = distributed.as_completed(futures)
        for fut in progress(done, desc=desc, total=len(futures)):
            k = index[fut.key]
            if fut.status == "finished":
                out[k] = fut.result()
                continue
            exc = fut.exception()
            if errors == "raise":
                raise exc
            out[k] = exc
    finally:
        client.cancel([f for f in futures if not f.done()])
    return out


def _one_thread(fn: Callable[..., R], *args: Any) -> R:
    """``fn(*args)`` on one BLAS thread: a task on a worker.

    The workers of :func:`cluster` start with one thread; this holds a worker someone
    else started to one as well.
    """
    with single_thread():
        return fn(*args)


def map_seeds(
    fn: Callable[..., R],
    items: Sequence[Any],
    seed: int,
    *,
    client: Any = None,
    desc: str = "",
) -> list[R]:
    """``[fn(item, child_k) for k, item in enumerate(items)]`` with independent seeds.

    ``child_k = numpy.random.SeedSequence(seed).spawn(len(items))[k]`` (pass it to
    ``numpy.random.default_rng``): task ``k``'s random numbers depend only on ``seed`` and
    ``k``, not on where or in which order the tasks run.
    """
    import numpy as np

    children = np.random.SeedSequence(seed).spawn(len(items))
    return map_tasks(fn, list(items), children, client=client, desc=desc)


def default_workers(tasks: int) -> int:
    """Worker processes for ``tasks`` tasks by default: one per core, at most one per task."""
    return max(1, min(os.cpu_count() or 1, tasks))
