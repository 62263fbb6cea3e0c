"""Child processes for the cross-process tests: the emulator's CLI and the
bench tool's CLI, with every read of their output under a time-out.

Every child starts in its own session (so its own process group) through
:func:`popen_group`, and ends through :func:`end_group`: the signal asked for
goes to the whole group, and the group is SIGKILLed afterwards whatever
happened, so that no grandchild (a shell's command, a Dask nanny's worker)
outlives the test. :func:`end_all` ends whatever a test left running (called
at the end of each pytest process by ``conftest.py``): a leaked emulator would
otherwise run on, and load the cores, for hours.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import can

REPO = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"

_LIVE: set[subprocess.Popen] = set()


def popen_group(argv: list[str], **kwargs) -> subprocess.Popen:
    """``subprocess.Popen(argv, **kwargs)`` in a new session (its own process
    group), remembered until :func:`end_group` ends it."""
    proc = subprocess.Popen(argv, start_new_session=True, **kwargs)
    _LIVE.add(proc)
    return proc


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):   # the group is gone already
        pass


def end_group(proc: subprocess.Popen, sig: int | None = signal.SIGTERM,
              timeout_s: float = 20.0) -> int:
    """End a child started by :func:`popen_group` and everything in its group.

    :param sig: sent to the group if the child still runs (``None``: none, only wait).
    :param timeout_s: how long the child has to end after ``sig`` before SIGKILL.
    :returns: the child's exit code (negative: the signal that ended it).
    """
    try:
        if proc.poll() is None and sig is not None:
            _signal_group(proc, sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
    finally:
        # always, also after a clean exit: a grandchild may still hold the group
        _signal_group(proc, signal.SIGKILL)
        proc.wait()
        _LIVE.discard(proc)
    return proc.returncode


def end_all() -> int:
    """SIGKILL every group still running from :func:`popen_group`; returns how many."""
    left = [p for p in _LIVE if p.poll() is None]
    for proc in list(_LIVE):
        end_group(proc, signal.SIGKILL, timeout_s=5.0)
    return len(left)


class Child:
    """A child process whose stdout lines are read by a thread (so a wait has a time-out)."""

    def __init__(self, argv: list[str]):
        self.proc = popen_group(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.stdout.append(line)
            self.lines.put(line)
        self.lines.put("")

    def wait_line(self, pattern: str, timeout_s: float = 90.0) -> re.Match:
        """The first stdout line matching ``pattern`` (AssertionError after ``timeout_s`` or at EOF)."""
        while True:
            try:
                line = self.lines.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s") from None
            if not line:
                raise AssertionError(f"process ended before {pattern!r}: {self.stderr_text()}")
            m = re.search(pattern, line)
            if m:
                return m

    def stderr_text(self) -> str:
        if self.proc.poll() is None:
            return "(running)"
        return self.proc.stderr.read()

    def wait(self, timeout_s: float = 120.0) -> int:
        """The exit code once the process ends by itself (killed after ``timeout_s``)."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            end_group(self.proc, signal.SIGKILL)
            raise AssertionError(f"still running after {timeout_s} s") from None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        """Send ``sig`` (if running) to its group and wait; SIGKILL if it does not end.
        Returns the exit code."""
        end_group(self.proc, sig, timeout_s)
        self._reader.join(timeout=5)
        return self.proc.returncode


class Emulator(Child):
    """``python -m ecu_emulator.cli`` in real time (or ``--fast``) on ``remote`` or ``udp_multicast``."""

    def __init__(self, *extra: str, transport: str = "remote", port: int | None = None,
                 fast: bool = False):
        self.transport = transport
        if transport == "remote":
            bus_args = ["--interface", "virtual", "--channel", f"sub-{uuid.uuid4().hex[:8]}",
                        "--serve-remote", f"127.0.0.1:{port or 0}"]
        else:
            self.port = port or 40000 + uuid.uuid4().int % 20000
            bus_args = ["--interface", "udp_multicast", "--channel", GROUP,
                        "--bus-kwargs", "hop_limit=0", f"port={self.port}", "fd=False"]
        super().__init__([sys.executable, "-m", "ecu_emulator.cli", *bus_args,
                          *(["--fast"] if fast else []), "--log-level", "warning", *extra])
        if transport == "remote":
            try:
                self.url = self.wait_line(r"(ws://127\.0\.0\.1:\d+/)").group(1)
            except BaseException:       # never started for the test: the test cannot stop it
                self.stop(signal.SIGKILL)
                raise
            self.port = int(self.url.rsplit(":", 1)[1].strip("/"))

    def bus_args(self) -> list[str]:
        """The bench tool's bus options for this emulator."""
        if self.transport == "remote":
            return ["-i", "remote", "-c", self.url]
        return ["-i", "udp_multicast", "-c", GROUP, "--bus-kwargs", "hop_limit=0",
                f"port={self.port}", "fd=False"]

    def bus(self, channel: str | None = None) -> can.BusABC:
        if self.transport == "remote":
            return can.Bus(interface="remote", channel=channel or self.url)
        return can.Bus(interface="udp_multicast", channel=GROUP, port=self.port, hop_limit=0,
                       fd=False)


def bench_tool(*args: str) -> Child:
    """``python -m bench_tool.cli ARGS`` as a child process."""
    return Child([sys.executable, "-m", "bench_tool.cli", *args])
