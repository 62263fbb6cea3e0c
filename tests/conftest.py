"""Shared pytest fixtures and the run's set-up."""

import os
from pathlib import Path

import pytest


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
