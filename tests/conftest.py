"""Shared pytest fixtures and the run's set-up."""

import os
import sys
from pathlib import Path

import pytest


def _bytecode_cached_outside_the_tree() -> None:
    """With ``PYTHONDONTWRITEBYTECODE`` set (this machine's environment sets it),
    nothing is cached: pytest rewrites the asserts of every test module again in
    each of its processes (controller and xdist workers) on every run, and every
    child process (emulator, bench-tool, README commands) compiles the project's
    modules again. Measured here: collection 6.3 s of CPU instead of 3.2 s, the
    whole suite about 55 s more CPU (notes/s14b.md). The test run keeps what the
    setting is there for, no ``__pycache__`` in the source tree, and caches
    bytecode under ``.venv/pycache`` instead (``sys.pycache_prefix``, which
    pytest's rewriter also follows; ``PYTHONPYCACHEPREFIX`` for the children).
    A stale file there is never used: a ``.pyc`` is checked against its
    source's mtime and size. numba's cache is not affected (it has its own)."""
    if not sys.dont_write_bytecode or sys.pycache_prefix:
        return
    prefix = str(Path(__file__).resolve().parents[1] / ".venv" / "pycache")
    sys.dont_write_bytecode = False
    sys.pycache_prefix = prefix
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    os.environ["PYTHONPYCACHEPREFIX"] = prefix


_bytecode_cached_outside_the_tree()


def pytest_configure(config):
    """SIGINT handled in every pytest process (see :func:`_sigint_handled`); and
    on the xdist controller, before the workers start: compile the plant's numba
    kernel once, so that the workers load it from numba's on-disk cache instead of
    compiling and writing it at the same time. numba's cache is not safe for
    concurrent writers (numba/numba#10128); seen here after the kernel's source
    changed as ``RuntimeError: In 'NRT_adapt_ndarray_to_python', 'descr' is NULL``
    in every later plant call of one worker."""
    _sigint_handled()
    if os.environ.get("PYTEST_XDIST_WORKER") is None and getattr(config.option, "numprocesses", None):
        from ecu_emulator.ecu import warm_up
        warm_up()


def _sigint_handled() -> None:
    """Undo an inherited "SIGINT ignored": a run started as a background job of a
    non-interactive shell (CI scripts, ``cmd &``, nohup) has it, every child would
    inherit it (ignored dispositions survive exec, and CPython then installs no
    KeyboardInterrupt handler), and the tests that stop a child as Ctrl-C does
    would see it run on (seen: dashboards "did not end after SIGINT", can.logger
    killed, ``bench-tool fleet`` finishing with 0 instead of 130). With Python's
    own handler here, children start with the default disposition."""
    import signal
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The project's shared folder (format pages, external data): the repo's sibling ``../shared``."""
    return Path(__file__).resolve().parents[1].parent / "shared"


def pytest_sessionfinish(session, exitstatus):
    """End any child process group a test left running (in this pytest process):
    every test ends its own children on every path; this is the backstop for one
    that did not (a leaked emulator would run on and load the cores)."""
    import warnings

    from procs import end_all
    left = end_all()
    if left:
        warnings.warn(f"{left} child process group(s) were still running at the end of the "
                      "session and were killed", stacklevel=1)
