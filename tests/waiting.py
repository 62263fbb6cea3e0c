"""Waiting in tests: on a condition with a deadline, never on a fixed sleep, and
never on a blocking read that could hang the run.

- :func:`wait_until` polls a condition until it holds or a deadline passes (then
  an ``AssertionError`` saying what was awaited and the last value seen);
- :class:`PipeReader` drains a child process's text pipe in a daemon thread (so
  the child never blocks on a full pipe) and lets a test wait for a line matching
  a pattern, with a deadline, instead of a bare ``readline()``.

Deadlines here are generous backstops (tens of seconds): a test waits for what
it needs and is over as soon as it holds; the deadline only turns a hang into a
clear failure.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from typing import IO, TypeVar

T = TypeVar("T")


def wait_until(condition: Callable[[], T], timeout_s: float, what: str,
               interval_s: float = 0.05) -> T:
    """Poll ``condition`` until it returns a truthy value, and return that value.

    :param condition: called repeatedly; its first truthy result is returned.
    :param timeout_s: give up after this many seconds.
    :param what: what is awaited, for the failure message.
    :param interval_s: pause between polls.
    :raises AssertionError: if the deadline passes first (with the last result).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                 f"last value: {value!r}")
        time.sleep(interval_s)


class PipeReader:
    """Reads a child process's text pipe line by line in a daemon thread.

    :param stream: a text-mode pipe (``Popen(..., text=True).stdout``).
    :param name: for failure messages.
    """

    def __init__(self, stream: IO[str], name: str = "pipe") -> None:
        self.name = name
        self._lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        self._thread = threading.Thread(target=self._drain, args=(stream,), daemon=True,
                                        name=f"reader-{name}")
        self._thread.start()

    def _drain(self, stream: IO[str]) -> None:
        try:
            for line in stream:
                with self._cond:
                    self._lines.append(line)
                    self._cond.notify_all()
        except ValueError:          # the pipe was closed under us
            pass
        finally:
            with self._cond:
                self._eof = True
                self._cond.notify_all()

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> re.Match[str]:
        """The first line so far or to come that matches ``pattern`` (``re.search``).

        :raises AssertionError: at end of stream or after ``timeout_s`` without a match.
        """
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        checked = 0
        with self._cond:
            while True:
                for line in self._lines[checked:]:
                    if m := rx.search(line):
                        return m
                checked = len(self._lines)
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    why = "end of stream" if self._eof else f"{timeout_s} s"
                    raise AssertionError(f"{self.name}: no line matching {pattern!r} "
                                         f"({why}); got {''.join(self._lines)!r}")
                self._cond.wait(left)

    def text(self, timeout_s: float = 10.0) -> str:
        """Everything read so far; waits up to ``timeout_s`` for the end of stream
        (call it after the process ended to get all of its output)."""
        self._thread.join(timeout_s)
        with self._cond:
            return "".join(self._lines)
