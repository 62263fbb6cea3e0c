"""Shared pytest fixtures and the run's set-up."""

import os
from pathlib import Path

import pytest


def pytest_configure(config):
    """On the xdist controller, before the workers start: compile the plant's numba
    kernel once, so that the workers load it from numba's on-disk cache instead of
    compiling and writing it at the same time. numba's cache is not safe for
    concurrent writers (numba/numba#10128); seen here after the kernel's source
    changed as ``RuntimeError: In 'NRT_adapt_ndarray_to_python', 'descr' is NULL``
    in every later plant call of one worker."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None and getattr(config.option, "numprocesses", None):
        from ecu_emulator.ecu import warm_up
        warm_up()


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
