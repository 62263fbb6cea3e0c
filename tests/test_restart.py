"""Restarts across processes, on ``remote`` and ``udp_multicast``:

- the bench client survives an emulator restart (SIGTERM, a new process on the
  same port or group): the remote bus reconnects (``bench_tool.reconnect``),
  the client forgets the ECU's alive counters so the new ECU's first valid
  frame is accepted (no counter error), and says so in its log and in the
  dashboard;
- the emulator survives a bench restart: a bench killed with SIGKILL (no
  traceback from the remote server) and a new bench process, which the ECU
  accepts from its first valid frame on.
"""

from __future__ import annotations

import logging
import signal
import socket
import time

import pytest

from bench_tool.client import BenchClient, CommandRejected, NoEcuResponse
from bench_tool.dashboard import DashboardModel, render_text
from bench_tool.reconnect import ReconnectingBus
from procs import Emulator, bench_tool

pytestmark = pytest.mark.slow
TRANSPORTS = ["remote", "udp_multicast"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_bus(emu: Emulator):
    if emu.transport == "remote":
        return ReconnectingBus(lambda: emu.bus())
    return emu.bus()


def wait_answering(client: BenchClient, timeout_s: float = 120.0) -> None:
    """Until a ping is acknowledged (start-up of a new emulator takes seconds)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client.ping()
            return
        except (NoEcuResponse, CommandRejected):
            assert time.monotonic() < deadline, "the emulator did not answer"


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_the_bench_survives_an_emulator_restart(transport, caplog):
    port = free_port() if transport == "remote" else None
    emu = Emulator(transport=transport, port=port)
    bus = open_bus(emu)
    client = BenchClient(bus, response_timeout_s=2.0)
    if isinstance(bus, ReconnectingBus):
        bus.on_reconnect = lambda: client.resync("bus reconnected")
    try:
        wait_answering(client)
        client.set_operating_point(n_engine_rpm=6000.0, t_inj_us=4500.0)
        client.next_cycles(3, timeout_s=60)
        counter_errors = client.rx_errors["counter"]
        assert client.link_events == []
        with caplog.at_level(logging.WARNING):
            assert emu.stop(signal.SIGTERM) == 0
            emu = Emulator(transport=transport, port=port if port else emu.port)
            wait_answering(client)
            # the new ECU runs the operating point the bench keeps sending
            client.next_cycles(3, timeout_s=60)
        assert client.rx_errors["counter"] == counter_errors
        assert client.link_events, "no resynchronisation noted"
        assert any("E2E counters resynchronised" in r.getMessage() for r in caplog.records)
        if transport == "remote":
            assert bus.link.reconnects >= 1
            assert any("bus reconnected" in r.getMessage() for r in caplog.records)
        model = DashboardModel(client)
        snap = model.snapshot()
        assert snap.link is not None and "resynchronised" in snap.link
        assert "link: " in render_text(snap)
    finally:
        client.close()
        bus.shutdown()
        emu.stop()


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_the_emulator_survives_a_bench_restart(transport):
    emu = Emulator(transport=transport)
    code = None
    try:
        first = bench_tool("monitor", "--plain", "--duration", "600", *emu.bus_args())
        observer_bus = emu.bus()
        # patient: a new emulator process takes seconds to start (JIT warm-up)
        observer = BenchClient(observer_bus, heartbeat=False, response_timeout_s=120)
        try:
            # the first bench is beating (the ECU sees its heartbeat), then dies
            observer.wait_for(lambda: "HeartbeatLost" not in observer.status().active_flags, 120)
            first.stop(signal.SIGKILL)
            observer.wait_for(lambda: "HeartbeatLost" in observer.status().active_flags, 60)
            second = bench_tool("set", "--rpm", "6000", "--t-inj", "4500", "--timeout", "20",
                                *emu.bus_args())
            assert second.wait(180) == 0, second.stdout
            # the ECU runs the new bench's operating point: cycles arrive, the emulator lives
            observer.next_cycles(2, timeout_s=60)
            assert emu.proc.poll() is None
            rejects = observer.status().reject_counters
            assert rejects.get("counter", 0) == 0, rejects
        finally:
            observer.close()
            observer_bus.shutdown()
    finally:
        code = emu.stop()
    stderr = emu.stderr_text()
    assert code == 0, stderr
    assert "Traceback" not in stderr, stderr    # a vanished bench is a log line at most
