"""The study engine on a real dask.distributed LocalCluster (no mocks):
serial and 2-worker results equal, a failing task named while the rest
completes, a worker killed mid-run, Ctrl-C, and the workers' set-up."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import cloudpickle
import numpy as np
import pytest

from ecu_emulator.studies.engine import (EngineConfig, EngineError, open_client, run_study,
                                         task_rng, task_seed)

# The workers cannot import this test module: ship its functions by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

GATE_TIMEOUT_S = 120.0


def seeded_task(arg: tuple[int, int]) -> float:
    """A pure task: a draw from its own seed; index 3 raises."""
    seed, i = arg
    if i == 3:
        raise ValueError(f"task {i} refuses")
    return float(task_rng(seed, i).normal())


def gated_task(arg: tuple[int, int, str]) -> float:
    """Like seeded_task but waits until the file ``gate`` exists (so a test
    controls when tasks may finish)."""
    seed, i, gate = arg
    t_end = time.monotonic() + GATE_TIMEOUT_S
    while not os.path.exists(gate):
        if time.monotonic() > t_end:
            raise TimeoutError("gate never opened")
        time.sleep(0.01)
    return float(task_rng(seed, i).normal())


def numba_threads(_: int) -> int:
    import numba
    return int(numba.config.NUMBA_NUM_THREADS)


def wait_for(cond, timeout_s: float = 60.0, what: str = "condition"):
    t_end = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def client():
    with open_client(EngineConfig(workers=2, progress=False)) as c:
        c.wait_for_workers(2, timeout=120)
        yield c


def test_task_seed_is_the_spawned_child():
    child = np.random.SeedSequence(7).spawn(5)[4]
    assert task_seed(7, 4).generate_state(4).tolist() == child.generate_state(4).tolist()
    assert task_seed(7, 4).generate_state(1)[0] != task_seed(7, 3).generate_state(1)[0]


def test_two_workers_equal_serial_and_a_failing_task_is_named(client):
    tasks = [(11, i) for i in range(8)]
    serial = run_study(seeded_task, tasks, EngineConfig(workers=0, progress=False))
    dist = run_study(seeded_task, tasks, client=client, config=EngineConfig(progress=False))
    assert [o.index for o in dist.outcomes] == list(range(8))
    assert dist.outcomes == serial.outcomes
    assert [o.index for o in dist.failures] == [3]
    assert dist.failures[0].error == "ValueError: task 3 refuses"
    assert dist.complete and not dist.ok
    assert all(o.ok for o in dist.outcomes if o.index != 3)
    assert "2 workers" in dist.engine


def test_workers_run_one_numba_thread(client):
    res = run_study(numba_threads, [0, 1, 2, 3], client=client,
                    config=EngineConfig(progress=False))
    assert [o.value for o in res.outcomes] == [1, 1, 1, 1]


def held_task(i: int) -> int:
    """Runs until the test sets the Dask event ``release`` (at most 120 s)."""
    from distributed import Event
    Event("release").wait(timeout=120)
    return i


def test_a_worker_holds_only_the_task_it_runs(client):
    """Worker saturation 1.0: with six tasks and two one-thread workers, each
    worker processes one and four wait on the scheduler (Dask's default
    would give each worker a second one behind the running one, which it
    may still hold at the end while the other worker idles)."""
    from distributed import Event
    # submitted as run_study does: one graph
    futures = client.map(held_task, range(6), key=[f"held-{i}" for i in range(6)], pure=False)
    try:
        def counts(dask_scheduler):
            return (sorted(len(ws.processing) for ws in dask_scheduler.workers.values()),
                    len(dask_scheduler.queued))
        assert wait_for(lambda: client.run_on_scheduler(counts) == ([1, 1], 4), 60,
                        "each worker running one task with four queued")
        # and it stays so while they run (not a moment between hand-outs)
        assert client.run_on_scheduler(counts) == ([1, 1], 4)
    finally:
        Event("release", client=client).set()
    assert client.gather(futures) == list(range(6))
    Event("release", client=client).clear()


def log_a_worker_error(_: int = 0) -> str:
    import logging
    logging.getLogger("distributed.worker").error("worker-side error log 7f3a")
    return "logged"


def test_worker_error_logs_do_not_reach_the_terminal(capfd):
    """A local worker's ERROR log (distributed closes the scheduler first, so a
    heartbeat in flight at the close logs a traceback: seen after a Ctrl-C of
    ``bench-tool fleet``) is not printed; a failing task is still reported
    with its outcome (test_two_workers_equal_serial_and_a_failing_task_is_named)."""
    with open_client(EngineConfig(workers=1, progress=False)) as c:
        c.wait_for_workers(1, timeout=120)
        assert set(c.run(log_a_worker_error).values()) == {"logged"}
    assert "worker-side error log 7f3a" not in capfd.readouterr().err


def thread_pools(_: int) -> tuple[int, int, int]:
    """(numba's configured threads, numba's threads for this task, the
    largest BLAS/OpenMP pool) as a task sees them."""
    import numba
    from threadpoolctl import threadpool_info
    return (int(numba.config.NUMBA_NUM_THREADS), int(numba.get_num_threads()),
            max(d["num_threads"] for d in threadpool_info()))


def test_a_task_runs_on_one_core_on_workers_that_were_given_two_threads():
    """A cluster whose workers start with two numba and BLAS threads (as
    under a main script that imports numba, or a cluster started by someone
    else): each task still runs single-threaded."""
    from distributed import Client, LocalCluster
    two = {"NUMBA_NUM_THREADS": "2", "OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2"}
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, env=two, silence_logs=50) as cluster, \
            Client(cluster) as c:
        res = run_study(thread_pools, [0, 1], client=c, config=EngineConfig(progress=False))
    assert [o.value for o in res.outcomes] == [(2, 1, 1), (2, 1, 1)]


def test_a_killed_worker_changes_nothing(client, tmp_path: Path):
    gate = str(tmp_path / "gate")
    tasks = [(5, i, gate) for i in range(6)]
    expected = [float(task_rng(5, i).normal()) for i in range(6)]
    box = {}
    runner = threading.Thread(target=lambda: box.setdefault(
        "res", run_study(gated_task, tasks, client=client, config=EngineConfig(progress=False))))
    runner.start()
    # Both workers hold a task (blocked on the gate): kill one of them.
    busy = wait_for(lambda: (lambda p: p if len(p) == 2 and all(p.values()) else None)(
        client.processing()), what="both workers busy")
    victim = sorted(busy)[0]
    pid = client.run(os.getpid, workers=[victim])[victim]
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: victim not in client.scheduler_info()["workers"], what="worker removed")
    Path(gate).touch()
    runner.join(timeout=180)
    assert not runner.is_alive()
    res = box["res"]
    assert res.ok
    assert [o.value for o in res.outcomes] == expected
    client.wait_for_workers(2, timeout=120)   # the nanny restarted it for the next tests


def test_ctrl_c_cancels_and_keeps_what_is_done(client, tmp_path: Path):
    gate = str(tmp_path / "gate")      # tasks 2.. wait on a gate opened only at the end
    tasks = [(9, i, gate if i >= 2 else "/") for i in range(6)]
    seen = []

    def ctrl_c_after_two(outcome):
        # Ctrl-C is a KeyboardInterrupt in the main thread, here at the moment
        # the second result has arrived.
        seen.append(outcome.index)
        if len(seen) == 2:
            raise KeyboardInterrupt

    res = run_study(gated_task, tasks, client=client, name="ctrlc",
                    config=EngineConfig(progress=False), on_outcome=ctrl_c_after_two)
    assert not res.complete and not res.ok
    assert [o.index for o in res.outcomes] == [0, 1]
    assert [o.value for o in res.outcomes] == [float(task_rng(9, i).normal()) for i in (0, 1)]
    Path(gate).touch()                 # free the workers of the cancelled, running tasks
    wait_for(lambda: not any(str(k).startswith("ctrlc-") for k in client.run_on_scheduler(
        _scheduler_keys)), what="tasks released")


def _scheduler_keys(dask_scheduler=None):
    return [str(k) for k in dask_scheduler.tasks]


def test_an_unreachable_scheduler_is_one_message():
    with pytest.raises(EngineError, match="cannot connect to the Dask scheduler at "
                                          "tcp://127.0.0.1:9"):
        run_study(seeded_task, [(0, 0)], EngineConfig(scheduler="tcp://127.0.0.1:9",
                                                      connect_timeout_s=2, progress=False))


def test_serial_path_ctrl_c_keeps_what_is_done():
    def interrupting(i):
        if i == 2:
            raise KeyboardInterrupt
        return i
    res = run_study(interrupting, [0, 1, 2, 3], EngineConfig(workers=0, progress=False))
    assert not res.complete
    assert [o.value for o in res.outcomes] == [0, 1]
