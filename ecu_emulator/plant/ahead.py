"""Plant events simulated ahead, on one background thread, while the caller works.

The ECU's engine cycle is: the controllers choose four patterns, the plant
integrates four events, the controllers measure them one by one. The
integrator (``_kernel.simulate_kernel``) is compiled without the GIL, so
the plant can integrate event k+1 on a second core while the controller's
Python measures event k; the cycle then costs about the larger of the two
parts instead of their sum. The traces are those of :func:`simulate_event`
(the kernel that ``simulate_batch`` runs per event, so the same numbers),
handed back in order.

One thread per process, started on first use (again in a forked child,
which has no copy of it). :func:`worthwhile` says whether a second core
is there to use: numba's thread count for the calling thread, which is 1
on a study's worker (``studies.engine`` limits each task to one core) and
under ``NUMBA_NUM_THREADS=1``; there the events run in the caller's
thread, as one ``simulate_batch`` call.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import numba

from .effects import Effect
from .drive import DrivePattern
from .parameters import InjectorParameters, OperatingPoint
from .simulate import Trace, simulate_batch, simulate_event

_lock = threading.Lock()
_executor: ThreadPoolExecutor | None = None
_executor_pid = -1


def worthwhile() -> bool:
    """True when the calling thread may use more than one core (numba's
    thread count): then :func:`traces` overlaps the plant with the caller."""
    return numba.get_num_threads() > 1


def _plant_thread() -> ThreadPoolExecutor:
    global _executor, _executor_pid
    with _lock:
        if _executor is None or _executor_pid != os.getpid():
            _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plant-ahead")
            _executor_pid = os.getpid()
        return _executor


def traces(params: Sequence[InjectorParameters], ops: Sequence[OperatingPoint],
           patterns: Sequence[DrivePattern], effects: tuple[Effect, ...] = (),
           background: bool = True) -> Iterator[Trace]:
    """The events' traces in order, simulated ahead of the caller.

    :param params: one parameter set per event.
    :param ops: one operating point per event.
    :param patterns: one drive pattern per event.
    :param effects: plant effects of every event.
    :param background: False runs them all first, in the calling thread
        (one ``simulate_batch`` call).
    :returns: an iterator; each ``next`` waits for that event only. An
        event that failed raises its error there; events not yet taken
        when the iterator is dropped are cancelled or finish unused.
    """
    if not background:
        yield from simulate_batch(list(params), list(ops), list(patterns), effects=effects)
        return
    pool = _plant_thread()
    futures: list[Future[Trace]] = [pool.submit(simulate_event, p, op, pat, effects)
                                    for p, op, pat in zip(params, ops, patterns, strict=True)]
    try:
        for fut in futures:
            yield fut.result()
    finally:
        for fut in futures:
            fut.cancel()
