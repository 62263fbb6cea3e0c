"""The study engine: many independent, seeded tasks on dask.distributed.

Specification:

* A study is one pure, module-level function applied to a list of task
  arguments (picklable values); the result of task ``i`` depends on its
  argument only. Randomness comes from :func:`task_seed` (the study seed and
  the task index as a NumPy ``SeedSequence`` spawn key), never from a global
  generator, so a result does not depend on which worker ran it, how many
  there were, or in which order tasks finished.
* :func:`run_study` runs the tasks and returns a :class:`StudyResult` whose
  outcomes are sorted by task index (one :class:`TaskOutcome` per task that
  finished or failed).
* Where they run (:class:`EngineConfig`): ``workers=0`` in this process, one
  after the other (the serial reference path, no Dask); otherwise on a
  ``dask.distributed`` cluster: a ``LocalCluster`` started here (processes,
  one thread each, scheduler and workers bound to 127.0.0.1, no dashboard,
  no statistical profiler, one task at a time per worker), or a running
  scheduler given by address (``tcp://host:8786``, a cluster started with
  ``dask scheduler`` / ``dask worker`` or any deployment Dask supports). On a cluster every task
  runs on one core: numba's and the BLAS libraries' thread pools are
  limited to one thread around the call (:func:`_on_one_core`), so ``W``
  single-threaded workers use ``W`` cores.
* Faults: a worker lost mid-run (killed, crashed) -> the scheduler runs its
  tasks on the remaining workers (``distributed.scheduler.allowed-failures``,
  3 by default: a task whose workers die more often than that fails with
  ``KilledWorker`` and is reported like any failed task); a task that raises
  -> its outcome carries ``error`` ("ExceptionType: message") and the other
  tasks go on; Ctrl-C (KeyboardInterrupt) -> the remaining tasks are
  cancelled and the result holds what finished, with ``complete=False``.
  The LocalCluster's worker processes are started with SIGINT ignored: a
  terminal's Ctrl-C goes to the whole process group, and only this process
  is to act on it (cancel, keep what finished, close the cluster), not each
  worker with a KeyboardInterrupt traceback of its own. A Ctrl-C while the
  cluster starts (those few seconds) is therefore ignored.
* Progress on stderr while it runs, when ``progress`` is set: a rich
  progress bar (tasks done / total, elapsed, ETA) on a terminal; elsewhere
  (a pipe, a CI log, where rich would draw only the final bar) one plain
  line ``NAME: D of N done`` after the first task and then at every
  hundredth of the study and at its end.
* Errors a user can cause (a scheduler that does not answer, a bad address)
  raise :class:`EngineError` with one clear message.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Sequence

import numpy as np

__all__ = ["EngineConfig", "EngineError", "StudyResult", "TaskOutcome", "engine_name",
           "open_client", "run_study", "task_seed", "task_rng"]

#: Environment of every worker the engine starts: one numba thread, so that
#: W single-threaded workers share W cores instead of each spawning its own
#: pool (the plant's batch kernel is a numba prange). It takes effect only
#: where the main script imports neither numba nor numpy (see
#: :func:`_on_one_core`, which makes sure of it for every task).
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1"}

#: Dask configuration of the local workers: no statistical profiler (it
#: samples the task thread's stack every 10 ms in a thread of its own,
#: under the GIL). Given to the Nanny as configuration, not as an
#: environment variable: the Nanny hands its own configuration to the
#: worker after the environment and would override it.
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}

#: Dask configuration of the local scheduler: a single-threaded worker holds
#: only the task it runs (saturation 1.0). Dask's default (1.1) rounds up to
#: two tasks per one-thread worker, so near the end of a study a worker can
#: sit idle while its neighbour still holds a queued task behind a running
#: one; a study's tasks take seconds, the scheduler's round trip to hand the
#: next one out milliseconds. A running cluster has its scheduler's own
#: setting (``DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION=1.0`` for
#: ``dask scheduler``, README).
SCHEDULER_CONFIG = {"distributed.scheduler.worker-saturation": 1.0}


class EngineError(RuntimeError):
    """A study that cannot start (no scheduler, bad address); one-line message."""


def task_seed(study_seed: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of task ``index`` of the study seeded ``study_seed``:
    the study's sequence with spawn key ``(index,)``, the same as the
    ``index``-th child of ``SeedSequence(study_seed).spawn`` (independent
    streams, whatever the number of tasks)."""
    if study_seed < 0 or index < 0:
        raise ValueError("study seed and task index must be >= 0")
    return np.random.SeedSequence(int(study_seed), spawn_key=(int(index),))


def task_rng(study_seed: int, index: int) -> np.random.Generator:
    """A generator on :func:`task_seed`."""
    return np.random.default_rng(task_seed(study_seed, index))


@dataclass(frozen=True)
class EngineConfig:
    """Where a study runs.

    ``scheduler``: address of a running scheduler (``tcp://host:8786``);
    None = a LocalCluster started here with ``workers`` worker processes
    (None = one per core, ``os.cpu_count()``); ``workers=0`` without a
    scheduler = serially in this process. ``connect_timeout_s``: how long to
    wait for a scheduler. ``progress``: show the progress bar.
    """

    scheduler: str | None = None
    workers: int | None = None
    connect_timeout_s: float = 10.0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.scheduler is not None and self.workers == 0:
            raise ValueError("workers=0 (serial) and a scheduler exclude each other")

    @property
    def serial(self) -> bool:
        return self.scheduler is None and self.workers == 0

    def n_local_workers(self) -> int:
        """Worker processes of the LocalCluster (without a scheduler)."""
        return self.workers if self.workers else max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class TaskOutcome:
    """One task: its index, its value (None when it failed) and the error
    ("ExceptionType: message", None when it succeeded)."""

    index: int
    value: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


@dataclass
class StudyResult:
    """Outcomes sorted by task index; ``complete`` is False after Ctrl-C
    (the missing tasks were cancelled); ``engine`` names what ran them."""

    n_tasks: int
    outcomes: list[TaskOutcome] = field(default_factory=list)
    complete: bool = True
    engine: str = ""
    wall_s: float = 0.0

    @property
    def failures(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if not o.ok]

    @property
    def ok(self) -> bool:
        """Complete and no task failed."""
        return self.complete and not self.failures

    def values(self) -> list[Any]:
        """Values of the successful tasks, by index."""
        return [o.value for o in self.outcomes if o.ok]


def engine_name() -> str:
    """``"dask.distributed <version>"``."""
    import distributed
    return f"dask.distributed {distributed.__version__}"


@contextlib.contextmanager
def open_client(config: EngineConfig) -> Iterator[Any]:
    """A ``distributed.Client`` for ``config`` (not for the serial path):
    connected to ``config.scheduler``, or to a LocalCluster started here and
    closed on exit. EngineError when the scheduler cannot be reached."""
    import dask
    from distributed import Client, LocalCluster
    if config.scheduler is not None:
        try:
            client = Client(config.scheduler, timeout=config.connect_timeout_s)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise EngineError(f"cannot connect to the Dask scheduler at {config.scheduler}: "
                              f"{type(exc).__name__}: {exc}".rstrip(": ")) from None
        try:
            yield client
        finally:
            client.close()
        return
    with _sigint_ignored_by_children(), dask.config.set(SCHEDULER_CONFIG):
        cluster = LocalCluster(n_workers=config.n_local_workers(), threads_per_worker=1,
                               processes=True, host="127.0.0.1", dashboard_address=None,
                               worker_dashboard_address=None, env=dict(WORKER_ENV),
                               # Only CRITICAL from the workers: every task's
                               # error comes back with its outcome, and the
                               # ERRORs a worker logs are races of closing
                               # (distributed closes the scheduler before the
                               # workers, so a heartbeat then in flight
                               # prints a traceback, seen after a Ctrl-C).
                               config=WORKER_CONFIG, silence_logs=logging.CRITICAL,
                               # No dashboard; the scheduler's small HTTP server
                               # (health, metrics) on a free port of 127.0.0.1
                               # instead of 8787, which another cluster may hold.
                               scheduler_kwargs={"dashboard": False,
                                                 "dashboard_address": "127.0.0.1:0"})
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


@contextlib.contextmanager
def _sigint_ignored_by_children() -> Iterator[None]:
    """SIGINT ignored while the body runs, so that the processes it starts
    inherit the ignored disposition (across exec; CPython then installs no
    KeyboardInterrupt handler in them). Only in the main thread (where Python
    handles signals); elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def run_study(fn: Callable[[Any], Any], tasks: Sequence[Any], config: EngineConfig = EngineConfig(),
              name: str = "task", client: Any = None,
              on_outcome: Callable[[TaskOutcome], None] | None = None) -> StudyResult:
    """Run ``fn(tasks[i])`` for every ``i`` (see the module docstring).

    :param fn: a pure module-level function (pickled by reference to workers).
    :param tasks: one picklable argument per task.
    :param config: where to run (ignored when ``client`` is given).
    :param name: prefix of the task keys (``name-<index>``) and the progress label.
    :param client: an open ``distributed.Client`` to use instead of ``config``.
    :param on_outcome: called in this thread with each outcome as it arrives.
    :returns: outcomes sorted by index; on Ctrl-C ``complete=False``.
    """
    t0 = time.perf_counter()
    on_outcome = on_outcome or (lambda o: None)
    if client is None and config.serial:
        res = _run_serial(fn, tasks, name, config.progress, on_outcome)
    elif client is not None:
        res = _run_dask(fn, tasks, name, config.progress, client, on_outcome)
    else:
        with open_client(config) as c:
            res = _run_dask(fn, tasks, name, config.progress, c, on_outcome)
    res.outcomes.sort(key=lambda o: o.index)
    res.wall_s = time.perf_counter() - t0
    return res


@contextlib.contextmanager
def _progress(enabled: bool, total: int, label: str) -> Iterator[Callable[[], None]]:
    """Progress on stderr (see the module docstring); yields ``advance()``."""
    if not enabled:
        yield lambda: None
        return
    from rich.console import Console
    console = Console(stderr=True)
    if not console.is_terminal:
        yield _plain_progress(total, label)
        return
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                  console=console, transient=False) as bar:
        tid = bar.add_task(label, total=total)
        yield lambda: bar.advance(tid)


def _plain_progress(total: int, label: str) -> Callable[[], None]:
    """``advance()`` printing ``LABEL: D of N done`` lines (first, every 1 %, last)."""
    step = max(1, total // 100)
    done = 0

    def advance() -> None:
        nonlocal done
        done += 1
        if done == 1 or done % step == 0 or done == total:
            print(f"{label}: {done} of {total} done", file=sys.stderr, flush=True)
    return advance


def _run_serial(fn, tasks, name, progress, on_outcome) -> StudyResult:
    res = StudyResult(len(tasks), engine="serial (this process)")
    with _progress(progress, len(tasks), name) as advance:
        try:
            for i, arg in enumerate(tasks):
                try:
                    outcome = TaskOutcome(i, fn(arg))
                except Exception as exc:   # a failed task is reported, the study goes on
                    outcome = TaskOutcome(i, error=_error_text(exc))
                res.outcomes.append(outcome)
                advance()
                on_outcome(outcome)
        except KeyboardInterrupt:
            res.complete = False
    return res


def _outcome(i: int, fut) -> TaskOutcome:
    """The outcome of a future that is done."""
    if fut.status == "finished":
        return TaskOutcome(i, fut.result())
    exc = fut.exception() if fut.status == "error" else None   # raised, or KilledWorker
    return TaskOutcome(i, error=_error_text(exc) if exc else f"task {fut.status}")


def _on_one_core(fn: Callable[[Any], Any], arg: Any) -> Any:
    """``fn(arg)`` with numba's and the BLAS libraries' thread pools limited
    to one thread (a worker's task). The environment (:data:`WORKER_ENV`)
    cannot promise it: a worker started by ``spawn`` first re-imports the
    parent's main script, and one that imports numpy or numba loads them
    before the Nanny sets the environment (measured: two numba threads per
    worker under ``scripts/bench_fleet.py``, so two workers ran four busy
    threads on two cores), and a cluster someone else started has whatever
    its workers were given."""
    import numba
    from threadpoolctl import threadpool_limits
    numba.set_num_threads(1)          # this thread's parallel regions (thread-local)
    with threadpool_limits(limits=1):
        return fn(arg)


def _run_dask(fn, tasks, name, progress, client, on_outcome) -> StudyResult:
    from distributed import as_completed
    n_workers = len(client.scheduler_info().get("workers", {}))
    res = StudyResult(len(tasks), engine=f"{engine_name()} ({n_workers} workers at "
                                         f"{client.scheduler.address})")
    keys = [f"{name}-{i}" for i in range(len(tasks))]
    index = {k: i for i, k in enumerate(keys)}
    # One graph (map), not one submit per task: the scheduler then sees the
    # whole study at once and queues it (SCHEDULER_CONFIG); tasks submitted
    # one by one are handed out before the group looks big enough to queue.
    futures = client.map(_on_one_core, [fn] * len(tasks), list(tasks), key=keys, pure=False)
    with _progress(progress, len(tasks), name) as advance:
        try:
            for fut in as_completed(futures):
                res.outcomes.append(_outcome(index[fut.key], fut))
                advance()
                on_outcome(res.outcomes[-1])
        except KeyboardInterrupt:
            res.complete = False
            # Keep what finished but was not recorded yet (also the one whose
            # result was being fetched when Ctrl-C came); cancel the rest.
            have = {o.index for o in res.outcomes}
            rest = [f for f in futures if index[f.key] not in have]
            res.outcomes += [_outcome(index[f.key], f) for f in rest if f.status == "finished"]
            client.cancel([f for f in rest if f.status != "finished"])
    return res
