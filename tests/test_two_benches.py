"""Two benches on one bus: one heartbeat keeps the ECU alive, not two.

Two benches beating at once interleave their alive counters, and the ECU's
counter check rejects about half of each one's heartbeats (every valid frame
resynchronises it), so a stall of either can reach the 500 ms heartbeat
time-out. A client with ``yield_heartbeat=True`` (the CLI's one-shot commands)
stays silent while another bench beats, takes over when it stops and falls
silent again when it is back; every client tells another bench's heartbeat from
the echo of its own (``udp_multicast`` echoes what it sends).

Where a test is about staying silent it gives the yielding client a take-over
time far above any stall of the other bench's thread on a loaded machine
(``takeover_s=WAIT_S``); the default 250-400 ms is what the take-over tests use.
"""

from __future__ import annotations

import uuid
from typing import Callable

import can
import pytest

from bench_tool.client import BenchClient
from test_can_integration import OP, SLOW_ECU_TIMEOUT_S, WAIT_S, InProcessEmulator

pytestmark = pytest.mark.slow


@pytest.fixture
def emulator_and_dashboard():
    """An in-process emulator at the default operating point, kept alive by a
    beating client (the dashboard), out of its safe state."""
    emu = InProcessEmulator()
    bus = emu.bus()
    dashboard = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)
    dashboard.set_operating_point(**OP)
    dashboard.wait_for(lambda: dashboard.status().state != "safe_state", WAIT_S)
    yield emu, dashboard
    dashboard.close()
    bus.shutdown()
    emu.close()


def _counter_rejects(emu: InProcessEmulator) -> int:
    return emu.node.stats.rejected_total["counter"]


def _silent_while_other_beats(client: BenchClient, n_beats: int) -> Callable[[], bool]:
    """A condition: ``client`` sent nothing while the other bench beat ``n_beats`` times."""
    seen = {"tx": -1, "foreign_at_tx": 0}

    def holds() -> bool:
        tx, foreign = client.frames_tx, client.foreign_heartbeats
        if tx != seen["tx"]:
            seen["tx"], seen["foreign_at_tx"] = tx, foreign
        return foreign - seen["foreign_at_tx"] >= n_beats
    return holds


def test_a_one_shot_client_is_silent_while_another_bench_beats(emulator_and_dashboard):
    emu, dashboard = emulator_and_dashboard
    before = _counter_rejects(emu)
    bus = emu.bus()
    one_shot = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S, yield_heartbeat=True,
                           takeover_s=WAIT_S)
    try:
        one_shot.wait_for(lambda: one_shot.foreign_heartbeats >= 5, WAIT_S)
        assert one_shot.frames_tx == 0          # not one heartbeat of its own
        ack = one_shot.set_strategy("nelder_mead")
        assert ack.result == "accepted"
        dashboard.wait_for(lambda: dashboard.status().strategy == "nelder_mead", WAIT_S)
        one_shot.wait_for(lambda: one_shot.foreign_heartbeats >= 10, WAIT_S)
        assert one_shot.frames_tx == ack.attempts   # the command, still no heartbeat
    finally:
        one_shot.close()
        bus.shutdown()
    # the ECU saw one bench's counters only
    assert _counter_rejects(emu) == before
    assert dashboard.foreign_heartbeats == 0


def test_a_one_shot_client_takes_over_and_hands_back(emulator_and_dashboard):
    emu, dashboard = emulator_and_dashboard
    bus = emu.bus()
    one_shot = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S, yield_heartbeat=True)
    try:
        one_shot.wait_for(_silent_while_other_beats(one_shot, 3), WAIT_S)
        dashboard.stop_heartbeat()              # the dashboard closed or stalled
        one_shot.wait_for(lambda: one_shot.frames_tx >= 5, WAIT_S)   # it took over
        one_shot.wait_for(lambda: one_shot.status().state != "safe_state", WAIT_S)
        assert one_shot.ping().result == "accepted"
        dashboard.start_heartbeat()             # back: the one-shot falls silent again
        one_shot.wait_for(_silent_while_other_beats(one_shot, 5), WAIT_S)
    finally:
        one_shot.close()
        bus.shutdown()


def test_two_yielding_clients_settle_on_one_heartbeat():
    emu = InProcessEmulator()
    buses = [emu.bus(), emu.bus()]
    clients = [BenchClient(b, response_timeout_s=SLOW_ECU_TIMEOUT_S, yield_heartbeat=True)
               for b in buses]
    try:
        a, b = clients
        # neither stays silent for good, and one of them does while the other beats
        a_quiet, b_quiet = _silent_while_other_beats(a, 5), _silent_while_other_beats(b, 5)
        a.wait_for(lambda: a_quiet() or b_quiet(), WAIT_S)
        a.wait_for(lambda: a.status().state != "safe_state", WAIT_S)
        assert a.ping().result == "accepted"
    finally:
        for c, bus in zip(clients, buses):
            c.close()
            bus.shutdown()
        emu.close()


def test_two_beating_benches_see_each_other_and_the_ecu_rejects_their_counters(
        emulator_and_dashboard):
    # the behaviour a yielding client avoids, and what the dashboard says about it
    emu, dashboard = emulator_and_dashboard
    before = _counter_rejects(emu)
    bus = emu.bus()
    second = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)
    try:
        dashboard.wait_for(lambda: dashboard.foreign_heartbeats >= 5, WAIT_S)
        second.wait_for(lambda: second.foreign_heartbeats >= 5, WAIT_S)
        dashboard.wait_for(lambda: _counter_rejects(emu) >= before + 3, WAIT_S)
        assert "another bench beats on this bus" in (dashboard.link_note or "")
    finally:
        second.close()
        bus.shutdown()


def test_own_echo_on_udp_multicast_is_not_another_bench():
    # udp_multicast hands a bus its own frames back: they must not count
    port = 40000 + uuid.uuid4().int % 20000
    kwargs = dict(interface="udp_multicast", channel="239.74.163.2", port=port,
                  hop_limit=0, fd=False)
    with can.Bus(**kwargs) as bus_a, can.Bus(**kwargs) as bus_b:
        a = BenchClient(bus_a)
        try:
            a.wait_for(lambda: a.frames_tx >= 5 and a.frames_rx >= 5, WAIT_S)   # echoes came
            assert a.foreign_heartbeats == 0
            assert a.link_note is None
            b = BenchClient(bus_b, yield_heartbeat=True, takeover_s=WAIT_S)
            try:
                b.wait_for(lambda: b.foreign_heartbeats >= 3, WAIT_S)
                assert b.frames_tx == 0
                assert a.foreign_heartbeats == 0    # b stayed silent
            finally:
                b.close()
        finally:
            a.close()
