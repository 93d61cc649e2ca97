"""pipeline.engine: one mechanism to map tasks serially or on a real Dask cluster."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.errors import InputError
from soundgeom.pipeline import engine
from soundgeom.pipeline.batch import WARM
from soundgeom.pipeline.engine import cluster, map_seeds, map_tasks


def _affine(x, a):
    return a * x + 1


def _fails_on_three(x):
    if x == 3:
        raise ValueError(f"bad item {x}")
    return x


def _draw(n, seq):
    return np.random.default_rng(seq).normal(size=n)


_WORKER_STATE = """
import json, os, sys

from soundgeom.pipeline import engine
from soundgeom.pipeline.batch import WARM
from soundgeom.pipeline.engine import cluster


def state():
    import os, sys

    from threadpoolctl import threadpool_info

    blas = sorted({d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"})
    return os.getpid(), all(m in sys.modules for m in WARM), blas, os.environ["MPLBACKEND"]


if __name__ == "__main__":
    if engine._fork_server(WARM) != "forkserver":
        print(json.dumps(None))
    else:
        with cluster(workers=2, warm=WARM) as c:
            states = list(c.run(state).values())  # on every worker, before any task
        print(json.dumps({"me": os.getpid(), "states": states}))
"""


def test_local_cluster_workers_start_warm_on_one_blas_thread(tmp_path):
    """The LocalCluster's worker processes come from the fork server: the ``warm`` modules
    are imported before their first task, with one BLAS thread (set before NumPy loads).
    In a fresh process: a fork server keeps the modules of the first cluster that started
    it, so another test's cluster in this process would decide them."""
    import json
    import subprocess
    import sys

    pytest.importorskip("threadpoolctl")
    script = tmp_path / "warm.py"
    script.write_text(_WORKER_STATE)
    run = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300, check=True
    )
    got = json.loads(run.stdout.strip().splitlines()[-1])
    if got is None:
        pytest.skip("no fork server on this platform")
    pids = {pid for pid, *_ in got["states"]}
    assert len(pids) == 2 and got["me"] not in pids  # two processes, not the caller
    for _, warm, blas, backend in got["states"]:
        assert warm and blas == [1] and backend == "Agg"


def test_no_fork_server_falls_back_to_spawn(monkeypatch):
    import multiprocessing

    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    assert engine._fork_server(WARM) == "spawn"


def test_map_tasks_in_order_serially_and_on_a_cluster(dask_client):
    xs, As = list(range(12)), [2] * 12
    serial = map_tasks(_affine, xs, As)
    assert serial == [2 * x + 1 for x in xs]
    assert map_tasks(_affine, xs, As, client=dask_client) == serial
    assert map_tasks(_affine, [], [], client=dask_client) == []


@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_map_tasks_errors(where, request):
    client = request.getfixturevalue("dask_client") if where == "cluster" else None
    got = map_tasks(_fails_on_three, range(5), client=client, errors="return")
    assert got[:3] == [0, 1, 2] and got[4] == 4
    assert isinstance(got[3], ValueError) and "bad item 3" in str(got[3])
    with pytest.raises(ValueError, match="bad item 3"):
        map_tasks(_fails_on_three, range(5), client=client)


def test_map_seeds_same_numbers_serially_and_on_a_cluster(dask_client):
    serial = map_seeds(_draw, [3, 4, 5], seed=11)
    dist = map_seeds(_draw, [3, 4, 5], seed=11, client=dask_client)
    for a, b in zip(serial, dist, strict=True):
        assert np.array_equal(a, b)
    # a reduced run repeats the first tasks of the full one; another seed differs
    assert np.array_equal(map_seeds(_draw, [3], seed=11)[0], serial[0])
    assert not np.array_equal(map_seeds(_draw, [3], seed=12)[0], serial[0])
    # independent streams per task, not one stream cut in pieces
    assert not np.array_equal(serial[1][:3], serial[0])


def test_cluster_arguments():
    with cluster() as c:
        assert c is None
    for bad in (0, -2, 1.5):
        with pytest.raises(InputError, match="workers"), cluster(workers=bad):
            pass
    with pytest.raises(InputError, match="not both"), cluster(workers=2, scheduler="tcp://x:1"):
        pass
    with pytest.raises(InputError, match="errors"):
        map_tasks(_affine, [1], [1], errors="ignore")


def _blas_threads(_=None):
    from threadpoolctl import threadpool_info

    return sorted({d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"})


@pytest.fixture
def two_blas_threads():
    """BLAS on two threads around the test (skipped where it cannot have two)."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        if _blas_threads() != [2]:
            pytest.skip("this BLAS does not run on two threads here")
        yield


def test_single_thread_holds_while_any_thread_is_inside(two_blas_threads):
    """The caller enters, thread A enters, the caller leaves: A is still on one thread (a
    plain ``threadpool_limits`` block would have restored the caller's two threads under
    it). Nested blocks change nothing."""
    import threading

    from soundgeom._threads import single_thread

    inside, left = threading.Event(), threading.Event()
    seen = {}

    def a():
        with single_thread():
            inside.set()
            left.wait(10)
            seen["a"] = _blas_threads()

    t = threading.Thread(target=a)
    with single_thread():
        with single_thread():
            assert _blas_threads() == [1]
        assert _blas_threads() == [1]
        t.start()
        assert inside.wait(10)
    left.set()
    t.join(10)
    assert seen["a"] == [1]


def test_single_thread_in_another_thread_after_the_main_thread(two_blas_threads):
    """threadpoolctl lets only its "controlling thread" set OpenBLAS's count: a block that
    began in the main thread must not keep another thread's later block from limiting."""
    import threading

    from soundgeom._threads import single_thread

    with single_thread():
        pass
    seen = {}

    def a():
        with single_thread():
            seen["a"] = _blas_threads()

    t = threading.Thread(target=a)
    t.start()
    t.join(10)
    assert seen["a"] == [1]
    assert _blas_threads() == [2]


def test_tasks_run_on_one_blas_thread_serially_and_on_a_cluster(two_blas_threads, dask_client):
    """Same thread count (and so the same summation order) wherever a task runs, and the
    caller's count back afterwards, also when a task fails while another still runs."""
    assert map_tasks(_blas_threads, range(3)) == [[1]] * 3
    assert map_tasks(_blas_threads, range(3), client=dask_client) == [[1]] * 3
    assert engine._one_thread(_blas_threads, 0) == [1]  # what a worker runs
    assert _blas_threads() == [2]
    with pytest.raises(ValueError, match="bad item 3"):
        map_tasks(_fails_on_three_slowly, [3, 1], client=dask_client)
    import time

    deadline = time.monotonic() + 60  # the slow task ends on its worker thread later
    while _blas_threads() != [2] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _blas_threads() == [2]


def _fails_on_three_slowly(x):
    import time

    if x != 3:
        time.sleep(0.5)
    return _fails_on_three(x)


_FRESH = """
import json
from soundgeom.pipeline.engine import map_tasks


def task(_):
    import scipy.linalg  # SciPy's own OpenBLAS, loaded inside the task
    from threadpoolctl import threadpool_info

    return sorted({d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"})


print(json.dumps(map_tasks(task, [0])))
"""


def test_blas_loaded_inside_a_task_is_limited_too(tmp_path):
    """A fresh process that imports only the engine: NumPy's and SciPy's BLAS (two
    libraries; SciPy's loads lazily) are both on one thread inside the task."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("threadpoolctl")
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"
    run = subprocess.run(
        [sys.executable, "-c", _FRESH], capture_output=True, text=True, timeout=120,
        env=env, check=True,
    )  # fmt: skip
    assert json.loads(run.stdout.strip().splitlines()[-1]) == [[1]]


def test_cluster_tasks_are_named_after_their_function(dask_client):
    """The tasks on the cluster carry the task function's name (not the one-thread
    wrapper's), as the dashboard and the scheduler's logs show them."""
    assert map_tasks(_affine, [1, 2], [3, 3], client=dask_client) == [4, 7]
    names = {k.split("-")[0] for k in dask_client.run_on_scheduler(_task_keys)}
    assert "affine" in names and "one_thread" not in names  # Dask drops the leading _


def _task_keys(dask_scheduler=None):
    return [str(k) for k in dask_scheduler.task_prefixes]
