"""Child processes for the cross-process tests: the emulator's CLI and the
bench tool's CLI, with every read of their output under a time-out."""

from __future__ import annotations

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


class Child:
    """A child process whose stdout lines are read by a thread (so a wait has a time-out)."""

    def __init__(self, argv: list[str]):
        self.proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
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
            self.proc.kill()
            raise AssertionError(f"still running after {timeout_s} s") from None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        """Send ``sig`` (if running) and wait; SIGKILL if it does not end. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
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
            self.url = self.wait_line(r"(ws://127\.0\.0\.1:\d+/)").group(1)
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
