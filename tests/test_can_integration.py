"""The bench client against the real emulator, at CAN level, through the client only.

Two transports:

- in one process: ``CanNode`` around the real ``Ecu`` in a thread, on python-can's
  ``virtual`` interface (a unique channel per test);
- across processes: ``python -m ecu_emulator.cli --interface virtual --serve-remote
  127.0.0.1:0 --fast`` in a child process, the client on python-can-remote's
  ``remote`` interface over 127.0.0.1; and the same process on python-can's own
  ``udp_multicast`` interface with ``hop_limit=0`` (host-local; a group port per
  emulator so parallel test workers do not hear each other).

Nothing of python-can is mocked. The emulator runs as fast as possible, so the
tests follow engine cycles (``cycle_reports``), never the wall clock.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from bench_tool.client import BenchClient, CommandRejected, NoEcuResponse, WaitTimeout
from cng_contract import e2e_protect
from ecu_emulator import cli
from ecu_emulator.can_node import CanNode
from ecu_emulator.controller.dfp import DFPOptimiser
from ecu_emulator.controller.strategies.nelder_mead import NelderMeadStrategy
from ecu_emulator.controller.strategies.spsa import SPSAStrategy
from ecu_emulator.ecu import Ecu, warm_up
from procs import end_group, popen_group
from waiting import PipeReader

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

# The client's response time-out where a test is not about it: the emulator shares
# two loaded cores with the test run, and a stall of a few seconds is no fault.
SLOW_ECU_TIMEOUT_S = 10.0
# A deadline for a condition the emulator reaches in a few cycles: only a backstop
# that turns a hang into a failure (the test goes on as soon as the condition holds).
WAIT_S = 60.0

# the default operating point of the scenarios
OP = dict(n_engine_rpm=6000.0, t_inj_us=4500.0, u_supply_V=13.5, p_gas_bar=8.0, T_coil_degC=20.0)


# ---------------------------------------------------------------------------- rigs

class InProcessEmulator:
    """The real Ecu behind a CanNode, run freely (``speed=None``) in a thread."""

    def __init__(self, seed: int = 0):
        warm_up()                       # as the CLI does: no JIT in the node's first cycle
        self.channel = f"integration-{uuid.uuid4().hex}"
        self.node_bus = can.Bus(interface="virtual", channel=self.channel)
        self.ecu = Ecu(seed=seed)
        self.node = CanNode(self.ecu, self.node_bus)
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="ecu")
        self.thread.start()

    def _run(self):
        try:
            self.node.run(self.stop, speed=None)
        except BaseException as exc:  # surfaced by close()
            self.error = exc

    def bus(self) -> can.BusABC:
        return can.Bus(interface="virtual", channel=self.channel)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=10)
        self.node_bus.shutdown()
        assert self.error is None, self.error


class SubprocessEmulator:
    """``python -m ecu_emulator.cli`` in a child process: serving its virtual bus on
    127.0.0.1 (free port) for python-can-remote, or on host-local UDP multicast."""

    GROUP = "239.74.163.2"

    def __init__(self, *extra: str, transport: str = "remote"):
        self.transport = transport
        if transport == "remote":
            bus_args = ["--interface", "virtual", "--channel", f"sub-{uuid.uuid4().hex[:8]}",
                        "--serve-remote", "127.0.0.1:0"]
        elif transport == "udp_multicast":
            self.port = 40000 + uuid.uuid4().int % 20000
            bus_args = ["--interface", "udp_multicast", "--channel", self.GROUP,
                        "--bus-kwargs", "hop_limit=0", f"port={self.port}", "fd=False"]
        else:
            raise ValueError(transport)
        self.proc = popen_group(
            [sys.executable, "-m", "ecu_emulator.cli", *bus_args, "--fast",
             "--log-level", "warning", *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # drained in threads: a bare readline() could hang the run, a full pipe the child
        self.out = PipeReader(self.proc.stdout, "emulator stdout")
        self.err = PipeReader(self.proc.stderr, "emulator stderr")
        if transport == "remote":
            try:    # "ecu-emulator: serving ws://127.0.0.1:PORT/"
                self.url = self.out.wait_for(r"(ws://127\.0\.0\.1:\d+/)", 60).group(1)
            except AssertionError as exc:
                end_group(self.proc, signal.SIGKILL)
                raise RuntimeError(f"emulator did not start: {exc} {self.err.text()}") from None

    def bus(self) -> can.BusABC:
        if self.transport == "remote":
            return can.Bus(interface="remote", channel=self.url)
        return can.Bus(interface="udp_multicast", channel=self.GROUP, port=self.port,
                       hop_limit=0, fd=False)

    def wait_ready(self, client: BenchClient, timeout_s: float = 60.0) -> None:
        """Until the process answers (start-up and the plant's JIT take some
        seconds; the multicast transport has no connection to wait for)."""
        deadline = time.monotonic() + timeout_s
        while True:
            assert self.proc.poll() is None, self.err.text()
            try:
                client.ping()
                return
            except CommandRejected:     # it answered
                return
            except NoEcuResponse:
                assert time.monotonic() < deadline, "emulator did not answer"

    def close(self) -> int:
        end_group(self.proc, signal.SIGTERM, timeout_s=60)
        self.stderr = self.err.text()
        self.out.text()
        self.proc.stdout.close()
        self.proc.stderr.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def remote_emulator():
    """One emulator process for the module's remote-transport tests (each test gets
    its own client and websocket connection)."""
    emu = SubprocessEmulator()
    yield emu
    rc = emu.close()
    assert rc == 0, emu.stderr


@pytest.fixture(scope="module")
def udp_emulator():
    """One emulator process on host-local UDP multicast for the module's tests."""
    emu = SubprocessEmulator(transport="udp_multicast")
    yield emu
    rc = emu.close()
    assert rc == 0, emu.stderr


@pytest.fixture(params=["virtual", "remote", "udp_multicast"])
def bench(request):
    """A connected BenchClient on a running emulator at the default operating point:
    a fresh in-process emulator, or a shared emulator process (reset to defaults)."""
    if request.param == "virtual":
        emu = InProcessEmulator()
    else:
        emu = request.getfixturevalue(
            "remote_emulator" if request.param == "remote" else "udp_emulator")
    bus = emu.bus()
    client = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)
    if request.param == "udp_multicast":
        emu.wait_ready(client)
    client.set_operating_point(**OP)
    if request.param != "virtual":   # undo what an earlier test may have left
        client.wait_for(lambda: client.status().state != "safe_state", WAIT_S)
        client.clear_manual_pattern()
        client.set_mode("closed_loop_2d")
        client.set_strategy("dfp")
        client.clear_faults()
        _settle_with_bench_reinit(client)
    yield client
    client.close()
    bus.shutdown()
    if request.param == "virtual":
        emu.close()


def _settle_with_bench_reinit(client: BenchClient, settle_cycles: int = 3) -> None:
    """Leave a shared emulator with ``bench_request`` as every stop's last reason.

    The reason a report carries is the last one, so an earlier test's reasons
    (a supply step to and back from 10 V) would otherwise be read as this
    test's. The default operating point is restored first; its own
    reinitialisation (supply_voltage) may land a cycle or two later, so the
    request is repeated until ``settle_cycles`` whole cycles in a row show
    bench_request everywhere.
    """
    deadline = time.monotonic() + WAIT_S
    while True:
        with client.cycle_reports(timeout_s=WAIT_S) as reports:
            assert client.request_reinit().result == "accepted"
            run = 0
            for cycle in reports:
                assert time.monotonic() < deadline, f"no settled bench_request cycle: {cycle}"
                if len(cycle.cylinders) != 4:
                    continue
                if all(r.reinit_reason_open == r.reinit_reason_close == "bench_request"
                       for r in cycle.cylinders):
                    run += 1
                    if run >= settle_cycles:
                        return
                elif run:
                    break      # a later reinitialisation overwrote ours: request again


def next_cycles(client: BenchClient, n: int, timeout_s: float = 90.0):
    """The next ``n`` complete engine cycles (all four cylinders)."""
    out = []
    deadline = time.monotonic() + timeout_s
    for cycle in client.cycle_reports():
        if len(cycle.cylinders) == 4:
            out.append(cycle)
        if len(out) >= n:
            return out
        assert time.monotonic() < deadline, f"only {len(out)} complete cycles in {timeout_s} s"
    raise AssertionError("unreachable")


# ----------------------------------------------------------------------- behaviour

def test_reports_status_and_cycle_grouping(bench, request):
    cycles = next_cycles(bench, 5)
    numbers = [c.engine_cycle for c in cycles]
    assert numbers == list(range(numbers[0], numbers[0] + 5))
    for c in cycles:
        assert sorted(r.cylinder for r in c.cylinders) == [1, 2, 3, 4]
        assert [r.cylinder for r in c.cylinders] == [1, 3, 4, 2]   # firing order
        for r in c.cylinders:
            assert r.complete and r.pattern is not None and r.w_open_true is not None
            assert 0 <= r.w_open <= 1 and 0 <= r.w_close <= 1
    # a status sent after those cycles: one sent before the first injection carries the
    # DBC start value (0 V), and five cycles can all arrive within one status period
    after = cycles[-1].cylinders[-1].rx_time
    st = bench.wait_for(lambda: (s := bench.status()).rx_time > after and s, WAIT_S)
    assert st.state in ("running", "degraded")
    assert st.u_supply_meas_V == pytest.approx(13.5, abs=0.5)
    assert st.p_gas_meas_bar == pytest.approx(8.0, abs=0.5)
    assert all(t is not None and -40 <= t <= 200 for t in st.coil_temps_degC)
    errors = dict(bench.rx_errors)
    if request.node.callspec.params["bench"] == "udp_multicast":
        # UDP drops datagrams when the receiving thread falls behind on loaded
        # cores (seen: 4 counter gaps in a flake-hunt run): a gap in the E2E
        # counter is then loss, not corruption, and must stay rare
        lost = errors.pop("counter")
        assert lost <= max(2, bench.frames_rx // 100), (lost, bench.frames_rx)
    assert sum(errors.values()) == 0, errors
    assert bench.latest(1) is not None and bench.latest(1).engine_cycle >= numbers[0]
    # next_cycles: only cycles completed after the call, consecutive
    last_before = bench.latest(2).engine_cycle
    fresh = bench.next_cycles(3, timeout_s=WAIT_S)
    assert [c.engine_cycle for c in fresh] == list(range(fresh[0].engine_cycle,
                                                         fresh[0].engine_cycle + 3))
    assert fresh[0].engine_cycle > last_before


def test_operating_point_change_reinitialises_and_energies_fall(bench):
    """Supply step 13.5 V -> 10 V (the controller benchmark's scenario), seen over CAN.

    Target as in scripts/bench_control.py: 90 % of the achievable reduction,
    ``W <= W_best + 0.1 (W_no_brake - W_best)``, with ``W_no_brake`` measured here
    in mode ``off`` and ``W_best`` bounded by the best energy the ECU reached.
    """
    next_cycles(bench, 40)                          # settled at 13.5 V
    bench.set_operating_point(u_supply_V=10.0)
    after = []
    deadline = time.monotonic() + WAIT_S
    for cycle in bench.cycle_reports():
        assert time.monotonic() < deadline
        if len(cycle.cylinders) != 4:
            continue
        if after or all(r.reinit_reason_open == "supply_voltage" for r in cycle.cylinders):
            after.append(cycle)
        if len(after) >= 30:
            break
    # the supervisor reinitialised every channel from the table
    first = after[0].cylinders
    assert all(r.reinit_reason_close == "supply_voltage" for r in first)
    assert all(r.iter_open <= 1 and r.iter_close <= 1 for r in first)
    # the same operating point without brake pulses
    bench.set_mode("off")
    off = [c for c in next_cycles(bench, 6) if all(r.state_open == "off" for r in c.cylinders)][-3:]
    assert len(off) == 3
    bench.set_mode("closed_loop_2d")
    cycles_needed, reductions = [], []
    for cyl in (1, 2, 3, 4):
        for key in ("w_open_true", "w_close_true"):
            series = [getattr(c.cylinder(cyl), key) for c in after]
            w_nb = statistics.median(getattr(c.cylinder(cyl), key) for c in off)
            w_best = min(series)
            threshold = w_best + 0.1 * (w_nb - w_best)
            cycles_needed.append(next(k + 1 for k, w in enumerate(series) if w <= threshold))
            reductions.append(w_nb / statistics.mean(series[4:10]))
    assert statistics.median(cycles_needed) <= 10, cycles_needed
    assert statistics.median(reductions) >= 10, reductions


def _until_every_stop_shows(reports, reason: str) -> None:
    """Consume ``reports`` (within WAIT_S) until every stop of every cylinder has
    shown ``reason`` as its last reinitialisation reason, each in its own cycle
    (the reinitialisations of one change need not land in one cycle)."""
    missing = {(c, stop) for c in (1, 2, 3, 4) for stop in ("open", "close")}
    deadline = time.monotonic() + WAIT_S
    for cycle in reports:
        missing -= {(r.cylinder, stop) for r in cycle.cylinders for stop in ("open", "close")
                    if getattr(r, f"reinit_reason_{stop}") == reason}
        if not missing:
            return
        assert time.monotonic() < deadline, f"no {reason} reason yet at {sorted(missing)}"


def _until_searched(reports, cylinder: int, *stops: str) -> None:
    """Consume ``reports`` (within WAIT_S) until ``cylinder``'s optimisers of
    ``stops`` have moved on since their last restart (a line minimisation done,
    or converged), so that a restart afterwards is seen (iteration 0, searching
    again) and a missing one is not mistaken for it."""
    deadline = time.monotonic() + WAIT_S
    for cycle in reports:
        r = cycle.cylinder(cylinder)
        if r is not None and all(getattr(r, f"iter_{stop}") >= 1
                                 or getattr(r, f"state_{stop}") == "converged" for stop in stops):
            return
        assert time.monotonic() < deadline, f"no line search done at cylinder {cylinder} {stops}"


def _first_with(reports, cylinder: int, stop: str, reason: str):
    deadline = time.monotonic() + WAIT_S
    for cycle in reports:
        r = cycle.cylinder(cylinder)
        if r is not None and getattr(r, f"reinit_reason_{stop}") == reason:
            return cycle, r
        assert time.monotonic() < deadline, f"no {reason} at cylinder {cylinder} {stop}"
    raise AssertionError("unreachable: the stream raises NoEcuResponse when it runs dry")


def test_requested_reinit_restarts_from_the_table(bench):
    # The reason reported is the last one. A supply step first reinitialises every
    # stop (the supervisor's reason); the request is sent only once the ECU measures
    # the new supply and every stop has shown that reinitialisation, so none of it
    # can land after the request, and a bench_request seen after it is this one.
    # (A fresh emulator has never seen a bench_request; a shared one was left with
    # bench_request everywhere by the fixture: a supply_voltage reason is this step's.)
    # And only once the cylinder's optimisers have moved on since (a line search
    # done, or converged), so that iteration 0 and a search going on after the
    # request show a restart that happened.
    with bench.cycle_reports(timeout_s=WAIT_S) as reports:
        bench.set_operating_point(u_supply_V=10.0)
        _until_every_stop_shows(reports, "supply_voltage")
        bench.wait_for(lambda: abs(bench.status().u_supply_meas_V - 10.0) < 0.5, WAIT_S)
        _until_searched(reports, 2, "open", "close")
        assert bench.request_reinit(cylinder=2).result == "accepted"
        cycle, r = _first_with(reports, 2, "open", "bench_request")
    assert r.reinit_reason_close == "bench_request"
    # restarted: no line search done, searching again
    assert r.iter_open == 0 and r.iter_close == 0
    assert r.state_open != "converged" and r.state_close != "converged", r
    # the other cylinders were left alone
    assert all(cycle.cylinder(c).reinit_reason_open != "bench_request" for c in (1, 3, 4))
    # one stop only
    with bench.cycle_reports(timeout_s=WAIT_S) as reports:
        _until_searched(reports, 3, "close")
        bench.request_reinit(cylinder=3, stop="closing")
        _, r3 = _first_with(reports, 3, "close", "bench_request")
    assert r3.reinit_reason_open != "bench_request" and r3.iter_close == 0
    assert r3.state_close != "converged", r3


def test_mode_change_takes_effect(bench):
    next_cycles(bench, 5)
    bench.set_mode("table_only")
    bench.wait_for(lambda: bench.status().mode == "table_only", WAIT_S)
    cycles = next_cycles(bench, 3)
    assert all(r.state_open == "table_only" and r.state_close == "table_only"
               for c in cycles for r in c.cylinders)
    bench.set_mode("off")
    bench.wait_for(lambda: bench.status().mode == "off", WAIT_S)
    cycles = next_cycles(bench, 3)
    assert all(r.state_open == "off" and r.pattern.t_b_o_us == 0 and r.pattern.t_b_c_us == 0
               for c in cycles for r in c.cylinders)
    bench.set_mode("closed_loop_2d")
    bench.wait_for(lambda: bench.status().mode == "closed_loop_2d", WAIT_S)


@pytest.fixture
def in_process():
    """(emulator, client) of a fresh in-process emulator at the default operating point."""
    emu = InProcessEmulator()
    bus = emu.bus()
    client = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)
    client.set_operating_point(**OP)
    yield emu, client
    client.close()
    bus.shutdown()
    emu.close()


def test_strategy_switch_over_can_runs_the_new_strategy(in_process):
    emu, bench = in_process
    ctrl = emu.ecu.controller
    assert bench.wait_for(lambda: bench.status().strategy, WAIT_S) == "dfp"
    # one cylinder's closing stop: acknowledged, restarted from the table, reported mixed
    with bench.cycle_reports(timeout_s=WAIT_S) as reports:
        _until_searched(reports, 2, "close")
        assert bench.set_strategy("nelder_mead", cylinder=2, stop="closing").result == "accepted"
        _, r = _first_with(reports, 2, "close", "bench_request")
    assert r.iter_close == 0 and r.reinit_reason_open != "bench_request"
    bench.wait_for(lambda: bench.status().strategy == "mixed", WAIT_S)
    assert isinstance(ctrl(2).optimiser("closing"), NelderMeadStrategy)
    assert isinstance(ctrl(2).optimiser("opening"), DFPOptimiser)
    assert isinstance(ctrl(1).optimiser("closing"), DFPOptimiser)
    # every cylinder and stop: the new optimisers are the ones told the measurements
    assert bench.set_strategy("spsa").result == "accepted"
    bench.wait_for(lambda: bench.status().strategy == "spsa", WAIT_S)
    spsa = {(c, s): ctrl(c).optimiser(s) for c in (1, 2, 3, 4) for s in ("opening", "closing")}
    assert all(isinstance(o, SPSAStrategy) for o in spsa.values())
    bench.wait_for(lambda: all(o.n_measurements >= 3 for o in spsa.values()), WAIT_S)
    assert all(ctrl(c).optimiser(s) is o for (c, s), o in spsa.items())


def test_unknown_strategy_value_is_rejected_and_counted(in_process):
    emu, bench = in_process
    next_cycles(bench, 2)
    before = bench.wait_for(lambda: bench.status().reject_counters.get("out_of_range") is not None
                            and bench.status(), WAIT_S).reject_counters["out_of_range"]
    # What a bench with a newer table would send: CMD_Strategy raw 9, not in this table.
    spec = bench.contract.by_name["BENCH_Command"]
    with can.Bus(interface="virtual", channel=emu.channel) as raw_bus:
        for counter in (7, 8):      # the second is in sequence after the first (resync)
            frame = bytearray(bench.contract.encode("BENCH_Command", {
                "CMD_Action": "set_strategy", "CMD_SeqNo": 201, "CMD_Strategy": "spsa"}, counter))
            frame[4] = (frame[4] & 0xF0) | 9
            e2e_protect(frame, spec.data_id)
            raw_bus.send(can.Message(arbitration_id=spec.frame_id, data=frame, is_extended_id=False))
    st = bench.wait_for(lambda: (s := bench.status()).ack_seq_no == 201 and s, WAIT_S)
    assert st.ack_result == "rejected_invalid"
    bench.wait_for(lambda: bench.status().reject_counters["out_of_range"] > before, WAIT_S)
    assert len(next_cycles(bench, 2)[-1].cylinders) == 4        # still running, unchanged
    assert bench.status().strategy == "dfp" and emu.ecu.strategy == "dfp"
    with pytest.raises(ValueError, match="SearchStrategy must be one of"):
        bench.set_strategy("cmaes")


def test_bench_tool_strategy_command_against_an_emulator_process(remote_emulator, capsys):
    from bench_tool.cli import main
    # the CLI's response time-out too: this test is not about it (see SLOW_ECU_TIMEOUT_S;
    # its 1.5 s default failed once in a flake hunt, the process silent for 1.7 s)
    args = ["--interface", "remote", "--channel", remote_emulator.url,
            "--timeout", str(SLOW_ECU_TIMEOUT_S)]
    bus = remote_emulator.bus()
    client = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)

    def cli(*words: str) -> int:
        # This client keeps beating, as a dashboard would: a one-shot command stays
        # silent beside it (two benches' alive counters interleaved are half rejected
        # by the ECU's counter check; seen once in CI: set_strategy rejected_state).
        # Whether it stays silent depends on this client's thread keeping time under
        # load (else the CLI takes over): tests/test_two_benches.py checks that part.
        return main([*words, *args])

    try:
        client.set_operating_point(**OP)
        # the shared process may sit in its safe state after a gap between this module's tests
        client.wait_for(lambda: client.status().state != "safe_state", WAIT_S)
        assert cli("strategy", "bayes", "--cylinder", "3", "--stop", "opening") == 0
        assert "strategy bayes on cylinder 3, opening stop(s) acknowledged" in capsys.readouterr().out
        client.wait_for(lambda: client.status().strategy == "mixed", WAIT_S)
        assert cli("strategy", "nelder_mead") == 0
        client.wait_for(lambda: client.status().strategy == "nelder_mead", WAIT_S)
    finally:
        # the process is shared, but the bench fixture sets dfp before each of its tests:
        # no assertion here that could hide the one above
        cli("strategy", "dfp")
        client.close()
        bus.shutdown()


def test_manual_override_obeyed_and_rejected_outside_safe_limits(bench):
    cycles = next_cycles(bench, 3)
    base = cycles[-1].cylinder(1).pattern
    want = (round(base.t_p_o_us) + 10, round(base.t_b_o_us), round(base.t_p_c_us) + 5,
            round(base.t_b_c_us))
    bench.set_manual_pattern(1, *want)
    bench.wait_for(lambda: (x := bench.latest(1)) and x.state_open == "manual" and x, WAIT_S)
    got = bench.wait_for(lambda: (x := bench.latest(1)) and x.pattern is not None and (
        round(x.pattern.t_p_o_us), round(x.pattern.t_b_o_us), round(x.pattern.t_p_c_us),
        round(x.pattern.t_b_c_us)) == want and x, WAIT_S)
    assert got.state_close == "manual"
    st = bench.status()
    assert st.flags["ManualOverride"] and st.mode == "mixed"
    others = next_cycles(bench, 2)[-1]
    assert all(others.cylinder(c).state_open != "manual" for c in (2, 3, 4))
    # far outside any safe limit: rejected and never applied
    with pytest.raises(CommandRejected, match="rejected_invalid"):
        bench.set_manual_pattern(1, 10, 2047, 10, 2047)
    for c in next_cycles(bench, 5):
        assert c.cylinder(1).pattern.t_b_o_us != 2047
    assert bench.wait_for(lambda: bench.status().reject_counters.get("out_of_range", 0) >= 1, WAIT_S)
    bench.clear_manual_pattern(1)
    bench.wait_for(lambda: (x := bench.latest(1)) and x.state_open != "manual", WAIT_S)
    bench.wait_for(lambda: not bench.status().flags["ManualOverride"], WAIT_S)


def test_heartbeat_loss_safe_state_and_recovery(bench):
    # a bench reinit first, so that a "fault" reason seen later comes from this recovery
    # and not from a safe state an earlier test left on the shared emulator
    assert bench.request_reinit().result == "accepted"
    next_cycles(bench, 3)
    bench.stop_heartbeat()
    st = bench.wait_for(lambda: (s := bench.status()).state == "safe_state" and s, WAIT_S)
    assert st.flags["HeartbeatLost"]
    frozen = next_cycles(bench, 3)     # the engine keeps running
    assert all(r.reinit_reason_open != "fault" for c in frozen for r in c.cylinders)
    with pytest.raises(CommandRejected, match="rejected_state"):
        bench.request_reinit()
    # the optimisers restart from the table after the safe state (reason fault). Each
    # cylinder must show it; not necessarily all in one cycle, since the supervisor may
    # reinitialise one again (e.g. its coil temperature moved) before the last shows it.
    # The stream is opened first so that no report after the recovery is missed.
    with bench.cycle_reports(timeout_s=WAIT_S) as reports:
        bench.start_heartbeat()
        st = bench.wait_for(lambda: (s := bench.status()).state != "safe_state" and s, WAIT_S)
        assert not st.flags["HeartbeatLost"]
        assert bench.ping().result == "accepted"
        seen: set[int] = set()
        deadline = time.monotonic() + WAIT_S
        for cycle in reports:
            seen |= {r.cylinder for r in cycle.cylinders if r.reinit_reason_open == "fault"}
            if seen == {1, 2, 3, 4} or time.monotonic() > deadline:
                break
    assert seen == {1, 2, 3, 4}
    assert bench.request_reinit().result == "accepted"


def test_invalid_requests_are_clear_errors(bench):
    with pytest.raises(ValueError, match="n_engine_rpm"):
        bench.set_operating_point(n_engine_rpm=9000)
    st = next_cycles(bench, 2)[-1]           # nothing was sent: the engine still runs
    assert len(st.cylinders) == 4
    with pytest.raises(ValueError):
        bench.set_mode("turbo")
    with pytest.raises(ValueError):
        bench.set_manual_pattern(5, 1, 1, 1, 1)
    with pytest.raises(ValueError):
        bench.set_manual_pattern(1, 9000, 1, 1, 1)
    with pytest.raises(WaitTimeout):
        bench.wait_for(lambda: False, 0.2)


def test_a_cycle_stream_buffers_from_its_creation_and_stops_when_closed(bench):
    """Cycles that complete between cycle_reports() and the first next() are not lost
    (a stream opened before a command sees every cycle after it)."""
    next_cycles(bench, 1)
    # cylinder 2 fires last: the cycles up to `before` were complete before the
    # stream existed, and the first to complete after it is at most `after` + 1
    # (bounds read around its creation, not assumed: a --fast emulator on loaded
    # cores completes several cycles between two statements of this test)
    before = bench.latest(2).engine_cycle
    stream = bench.cycle_reports(timeout_s=WAIT_S)
    after = bench.latest(2).engine_cycle
    bench.wait_for(lambda: (r := bench.latest(2)) and r.engine_cycle >= after + 4, WAIT_S)
    first = next(stream)
    assert before < first.engine_cycle <= after + 1, (before, first.engine_cycle, after)
    following = [next(stream).engine_cycle for _ in range(3)]
    assert following == list(range(first.engine_cycle + 1, first.engine_cycle + 4))
    stream.close()
    with pytest.raises(StopIteration):
        next(stream)


def test_flood_of_bad_frames_is_counted_and_the_ecu_keeps_running():
    """10,000 frames/s for 2 s from a second sender (garbage, bad CRC, replays), seen
    through the client: every one counted in ECU_RejectCounters, control goes on.

    The replayed heartbeat resynchronises the ECU's counter check on every copy (the
    contract's rule), so the real bench's heartbeats can fail it and the ECU may fall
    back to its safe state meanwhile; it must recover once the flood stops."""
    emu = InProcessEmulator()
    bus, attacker = emu.bus(), emu.bus()
    # the flood shares the ECU's process: a stall of seconds under load is no fault
    client = BenchClient(bus, response_timeout_s=SLOW_ECU_TIMEOUT_S)
    try:
        client.set_operating_point(**OP)
        client.clear_faults()
        before = client.next_cycles(1, timeout_s=WAIT_S)[0].engine_cycle
        hb = client.contract.by_name["BENCH_Heartbeat"]
        replay = can.Message(arbitration_id=hb.frame_id, is_extended_id=False,
                             data=client.contract.encode("BENCH_Heartbeat", {
                                 "HB_ProtocolVersion": 1, "HB_BenchTime_s": 0.0}, 7))
        frames = [can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=hb.frame_id, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=hb.frame_id, data=bytes(5), is_extended_id=False),
                  replay]
        sent = 0
        t0 = time.monotonic()
        while sent < 20_000:            # at most 10,000 frames/s: >= 2 s
            target = min(20_000, int((time.monotonic() - t0) * 10_000))
            while sent < target:
                attacker.send(frames[sent % len(frames)])
                sent += 1
            time.sleep(0.002)
        # Each reason is waited for on its own: the counters come in two pages sent at
        # different times, and the bench's own heartbeats add to "counter", so a sum
        # over one snapshot can reach the total before the other page has caught up.
        # The replayed heartbeat is CRC-valid: accepted (or counter) once, then counter.
        wanted = {"unknown_id": sent // 4, "length": sent // 4, "crc": sent // 4,
                  "counter": sent // 4 - 1}
        seen: dict[str, int] = {}

        def all_counted():
            seen.update(client.status().reject_counters)
            return all(seen.get(k, -1) >= n for k, n in wanted.items())

        try:
            client.wait_for(all_counted, 60)
        except (WaitTimeout, NoEcuResponse) as exc:
            pytest.fail(f"rejections not all counted ({exc}): wanted {wanted}, last seen {seen}")
        # only the attacker sends these: counted once each, not more
        assert {k: seen[k] for k in ("unknown_id", "length", "crc")} == {
            k: wanted[k] for k in ("unknown_id", "length", "crc")}
        assert client.next_cycles(3, timeout_s=WAIT_S)[-1].engine_cycle > before
        client.wait_for(lambda: client.status().state in ("running", "degraded"), WAIT_S)
        assert client.ping().result == "accepted"
        assert emu.node.stats.cycles > 0 and emu.thread.is_alive()
    finally:
        client.close()
        bus.shutdown()
        attacker.shutdown()
        emu.close()


def test_remote_server_does_not_serve_files_outside_its_web_folder(remote_emulator):
    import http.client
    host, port = re.match(r"ws://([\d.]+):(\d+)/", remote_emulator.url).groups()
    for path in ("/../../../../../../../../etc/hostname", "/%2e%2e/%2e%2e/etc/hostname"):
        conn = http.client.HTTPConnection(host, int(port), timeout=5)
        conn.request("GET", path)
        resp = conn.getresponse()
        assert resp.status == 404, path
        resp.read()
        conn.close()


# ----------------------------------------------------------------------- no ECU

def test_first_operating_point_must_define_the_engine():
    with can.Bus(interface="virtual", channel=f"empty-{uuid.uuid4().hex}") as bus, \
            BenchClient(bus, heartbeat=False) as client:
        with pytest.raises(ValueError, match="first operating point"):
            client.set_operating_point(u_supply_V=12.0)
        with pytest.raises(ValueError, match="n_engine_rpm"):
            client.set_operating_point(n_engine_rpm=-5, t_inj_us=4500)
        assert client.frames_tx == 0


def test_no_ecu_is_a_clear_error_after_the_response_timeout():
    """Every blocking call ends with NoEcuResponse once the ECU has been silent for
    ``response_timeout_s`` (1.5 s by default: the contract's "clear error within 2 s"),
    however long the caller was willing to wait. The bound checked is generous
    (scheduling under load); what it catches is a call that waits for its own,
    longer time-out or forever (the wait_for below asks for 30 s)."""
    with can.Bus(interface="virtual", channel=f"empty-{uuid.uuid4().hex}") as bus, \
            BenchClient(bus) as client:
        assert client.response_timeout_s <= 2.0
        calls = [lambda: client.set_mode("off"), lambda: client.set_operating_point(**OP),
                 lambda: next(client.cycle_reports()),
                 lambda: client.wait_for(lambda: client.latest(1), 30),
                 lambda: client.status()]
        errors, times = [None] * len(calls), [None] * len(calls)

        def call(k):
            t0 = time.monotonic()
            try:
                calls[k]()
            except Exception as exc:  # noqa: BLE001 - checked below
                errors[k] = exc
            times[k] = time.monotonic() - t0

        threads = [threading.Thread(target=call, args=(k,)) for k in range(len(calls))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        for exc, dt in zip(errors, times):
            assert isinstance(exc, NoEcuResponse) and "no ECU answering" in str(exc), exc
            assert dt < client.response_timeout_s + 10, dt


def test_emulator_process_dies_then_clear_error():
    emu = SubprocessEmulator()
    bus = emu.bus()
    client = BenchClient(bus)
    try:
        client.set_operating_point(**OP)
        end_group(emu.proc, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(NoEcuResponse):
            client.ping()
        # a generous bound (load): what it catches is a ping that hangs
        assert time.monotonic() - t0 < client.response_timeout_s + 10
    finally:
        client.close()
        try:
            bus.shutdown()
        except OSError:            # python-can-remote: the peer is gone
            can.BusABC.shutdown(bus)   # mark it shut down, or __del__ tries again
        emu.close()


# ---------------------------------------------------------------------- the process

def test_cli_ends_by_itself_after_n_cycles(caplog):
    caplog.set_level(logging.INFO)
    assert cli.main(["--interface", "virtual", "--channel", uuid.uuid4().hex, "--fast",
                     "--cycles", "20"]) == 0
    assert "stopped after 20 cycles" in caplog.text


def test_cli_usage_and_bus_errors_have_exit_codes_and_one_message(capsys, monkeypatch, tmp_path):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "Exit codes" in out and "--serve-remote" in out and "--channel" in out
    for args in (["--speed", "0", "-i", "virtual"], ["--bogus"], ["--cycles", "x"],
                 ["-i", "virtual", "--serve-remote", "0.0.0.0:1"],
                 ["-i", "virtual", "--serve-remote", "127.0.0.1"],
                 ["-i", "udp_multicast"],
                 ["-i", "socketcan", "-c", "can0", "--serve-remote"]):
        assert cli.main(args) == 2, args
        err = capsys.readouterr().err
        assert "error" in err and "Traceback" not in err, (args, err)
    for k in [k for k in os.environ if k.startswith("CAN_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli.main(["--duration", "1"]) == 2
    assert "no usable CAN interface" in capsys.readouterr().err
    assert cli.main(["-i", "socketcan", "-c", "nosuchcan0", "--duration", "1"]) == 3
    err = capsys.readouterr().err
    assert "cannot open CAN bus" in err and "Traceback" not in err


def test_cli_honours_can_interface_environment_variables(monkeypatch, caplog):
    caplog.set_level(logging.INFO)
    channel = f"from-env-{uuid.uuid4().hex[:6]}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    assert cli.main(["--cycles", "3", "--fast"]) == 0
    assert channel in caplog.text and "stopped after 3 cycles" in caplog.text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_process_stops_cleanly_on_signals(sig):
    emu = SubprocessEmulator()
    bus = emu.bus()                 # a connected remote client must not block the shutdown
    emu.proc.send_signal(sig)
    assert emu.proc.wait(timeout=60) == 0   # generous (load): catches a hang
    try:
        bus.shutdown()
    except OSError:
        can.BusABC.shutdown(bus)
    rc = emu.close()
    assert rc == 0 and "Traceback" not in emu.stderr
