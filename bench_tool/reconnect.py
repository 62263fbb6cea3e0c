"""A python-can bus that survives the loss of its connection.

A ``remote`` bus (python-can-remote's WebSocket) dies with the emulator that
serves it: its ``recv`` raises once the socket closes, and python-can's
``Notifier`` then stops for good. :class:`ReconnectingBus` wraps the real bus,
opened by a factory: when a ``recv`` or ``send`` fails it closes the dead bus,
logs it, and re-opens it every ``retry_s`` from the receive side until the
factory succeeds (then logs the reconnection and calls ``on_reconnect``). In
between, ``recv`` returns None (no frame) and ``send`` raises
``can.CanOperationError``, which the bench client turns into its usual
"no ECU answering" errors.

Connectionless buses (``udp_multicast``, ``virtual``, SocketCAN) never fail
this way; an emulator restart on them is a silence on the bus, which
:class:`bench_tool.client.BenchClient` detects itself (see its
``ECU_GAP_S``). Either way the client forgets the ECU's alive counters, so
the first valid frame after the gap is accepted (dbc/README.md).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can

log = logging.getLogger(__name__)


@dataclass
class LinkState:
    """What the wrapper saw of its connection (for the dashboard and the log)."""

    up: bool = True
    drops: int = 0
    reconnects: int = 0
    last_event: str | None = None
    down_since: float | None = None     # time.monotonic() of the last drop


class ReconnectingBus(can.BusABC):
    """A bus opened by ``open_bus`` and re-opened whenever it fails.

    :param open_bus: factory of the real bus (called once at once; errors of
        that first call propagate, so a bus that never worked is an error).
    :param retry_s: time between reconnection attempts [s].
    :param on_reconnect: called (from the receiving thread) after each reconnection.
    """

    def __init__(self, open_bus: Callable[[], can.BusABC], *, retry_s: float = 0.5,
                 on_reconnect: Callable[[], None] | None = None):
        self._open = open_bus
        self._retry_s = retry_s
        self._lock = threading.Lock()
        self._reconnect_lock = threading.Lock()
        self._inner: can.BusABC | None = open_bus()
        self._next_try = 0.0
        self.on_reconnect = on_reconnect
        self.link = LinkState()
        self.channel_info = f"{self._inner.channel_info} (reconnecting)"
        super().__init__(channel=getattr(self._inner, "channel", None))

    def _recv_internal(self, timeout: float | None):
        inner = self._inner
        if inner is None:
            if not self._reconnect():
                time.sleep(self._retry_s if timeout is None else min(timeout, self._retry_s))
                return None, False
            inner = self._inner
        try:
            return inner.recv(timeout), False
        except Exception as exc:  # python-can and python-can-remote raise many types on a dead peer
            self._lost(inner, exc)
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        inner = self._inner
        if inner is None and self._reconnect():   # a send-only user has no receive side to do it
            inner = self._inner
        if inner is None:
            raise can.CanOperationError(f"bus down since {self._down_for():.1f} s, reconnecting")
        try:
            inner.send(msg, timeout)
        except Exception as exc:  # the same: a dead peer shows on send too
            self._lost(inner, exc)
            raise can.CanOperationError(f"bus lost: {type(exc).__name__}: {exc}") from exc

    def shutdown(self) -> None:
        with self._lock:
            inner, self._inner = self._inner, None
        if inner is not None:
            _close(inner)
        super().shutdown()

    def _down_for(self) -> float:
        since = self.link.down_since
        return 0.0 if since is None else time.monotonic() - since

    def _lost(self, inner: can.BusABC, exc: Exception) -> None:
        with self._lock:
            if self._inner is not inner:
                return          # the other thread saw it first
            self._inner = None
            self.link.up = False
            self.link.drops += 1
            self.link.down_since = time.monotonic()
            self.link.last_event = (f"{time.strftime('%H:%M:%S')} bus lost "
                                    f"({type(exc).__name__}: {exc}), reconnecting")
        log.warning("bus lost (%s: %s); reconnecting every %.1f s", type(exc).__name__, exc,
                    self._retry_s)
        _close(inner)

    def _reconnect(self) -> bool:
        """One rate-limited attempt (from whichever thread gets here first)."""
        if not self._reconnect_lock.acquire(blocking=False):
            return False
        try:
            return self._try_open()
        finally:
            self._reconnect_lock.release()

    def _try_open(self) -> bool:
        now = time.monotonic()
        if self._inner is not None or now < self._next_try or self._is_shutdown:
            return False
        self._next_try = now + self._retry_s
        try:
            inner = self._open()
        except Exception as exc:  # noqa: BLE001 - still down; try again later
            log.debug("reconnect failed: %s", exc)
            return False
        down = self._down_for()
        with self._lock:
            self._inner = inner
            self.link.up = True
            self.link.reconnects += 1
            self.link.last_event = f"{time.strftime('%H:%M:%S')} reconnected after {down:.1f} s"
        log.warning("bus reconnected after %.1f s", down)
        if self.on_reconnect is not None:
            self.on_reconnect()
        return True


def _close(bus: can.BusABC) -> None:
    """Shut a bus down whose peer may be gone (closing it may then fail in any way)."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001
        log.debug("closing the lost bus failed", exc_info=True)
        bus._is_shutdown = True    # python-can would retry (and warn) when it is collected
