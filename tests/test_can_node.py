"""CanNode at unit level: codec, E2E, counters, reject counting, flood, heartbeat, fuzz.

The node is driven deterministically (``clock="emulated"``, ``advance``/``poll_once``,
no sleeping) on python-can's virtual bus. Frames are built and read here with
cantools and autosar-e2e directly, independently of the node's own codec.

Most tests use ``SpyEcu``, a recording test double with the Ecu's API, so
that every call the node makes can be asserted; the tests at the end run the
same checks against the real ``ecu_emulator.ecu.Ecu``.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import threading
import uuid
from pathlib import Path

import can
import cantools
import pytest
from e2e import p01
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cng_contract import ContractError
from ecu_emulator.can_node import REJECT_REASONS, CanNode, DbcContract, find_dbc
from ecu_emulator.ecu_types import (
    ControlMode, CycleReport, CylinderReport, EcuStatus, OperatingPointCommand, OptimiserState,
    PulsePatternUs, ReinitReason, UnsafePatternError,
)

REPO = Path(__file__).resolve().parent.parent
DBC_PATH = REPO / "dbc" / "cng_injector.dbc"
DB = cantools.database.load_file(str(DBC_PATH), strict=True)
BENCH_IDS = {m.frame_id for m in DB.messages if m.senders == ["BENCH"]}
HAVE_ECU = importlib.util.find_spec("ecu_emulator.ecu") is not None
needs_ecu = pytest.mark.skipif(not HAVE_ECU, reason="ecu_emulator/ecu.py not there yet")


# ------------------------------------------------------------------------ test double

class SpyEcu:
    """Records every call; answers like the Ecu API (4 cylinders, firing order 1-3-4-2).

    Manual patterns with any width above ``max_width_us`` are refused with
    UnsafePatternError, like the real Ecu's safe limits.
    """

    n_cylinders = 4
    firing_order = (1, 3, 4, 2)
    max_width_us = 500.0

    def __init__(self):
        self.cycle = 0
        self.rpm = 6000.0
        self.mode = ControlMode.CLOSED_LOOP_2D
        self.strategy = "dfp"
        self.manual: list[PulsePatternUs | None] = [None] * 4
        self.safe_reasons: list[str] = []
        self.safe = False
        self.calls: list[tuple] = []
        self.base = PulsePatternUs(310.4, 120.6, 205.0, 80.0)
        self.w = (1.5e-3, 2.5e-3, 1.6e-3, 2.6e-3)
        self.iterations = (3, 4)

    @property
    def cycle_period_s(self) -> float:
        return 120.0 / self.rpm

    def set_operating_point(self, cmd: OperatingPointCommand) -> None:
        if cmd.n_engine_rpm is not None and not 200 <= cmd.n_engine_rpm <= 8000:
            raise ValueError(f"engine speed {cmd.n_engine_rpm} rpm out of range")
        if cmd.u_supply_V is not None and cmd.u_supply_V < 6:
            raise ValueError("supply voltage below 6 V")
        self.calls.append(("op", cmd))
        if cmd.n_engine_rpm is not None:
            self.rpm = cmd.n_engine_rpm

    def request_reinit(self, cylinder=None, stop=None) -> None:
        self.calls.append(("reinit", cylinder, stop))

    def set_mode(self, mode) -> None:
        self.calls.append(("mode", mode))
        self.mode = mode

    def set_strategy(self, strategy, cylinder=None, stop=None) -> None:
        self.calls.append(("strategy", strategy, cylinder, stop))
        self.strategy = strategy if cylinder is None and stop is None else "mixed"

    def safe_limits_us(self, cylinder):
        return {"t_b_o_us": (0.0, self.max_width_us), "t_b_c_us": (0.0, self.max_width_us)}

    def set_manual_pattern(self, cylinder, pattern) -> None:
        self.calls.append(("manual", cylinder, pattern))
        if pattern is not None and max(pattern.t_b_o_us, pattern.t_b_c_us) > self.max_width_us:
            raise UnsafePatternError(f"brake width above {self.max_width_us} us")
        for i in range(4):
            if cylinder is None or cylinder == i + 1:
                self.manual[i] = pattern

    def enter_safe_state(self, reason: str) -> None:
        self.calls.append(("safe", reason))
        self.safe = True
        self.manual = [None] * 4

    def leave_safe_state(self) -> None:
        self.calls.append(("leave",))
        self.safe = False

    def step(self) -> CycleReport:
        self.cycle += 1
        reports = []
        for c in self.firing_order:
            pattern = self.manual[c - 1] or self.base
            state = OptimiserState.MANUAL if self.manual[c - 1] else OptimiserState.GRADIENT
            reports.append(CylinderReport(
                cylinder=c, pattern=pattern, w_open=self.w[0], w_close=self.w[1],
                w_open_true=self.w[2], w_close_true=self.w[3],
                iter_open=self.iterations[0], iter_close=self.iterations[1],
                state_open=state, state_close=OptimiserState.LINE_SEARCH,
                reinit_reason_open=ReinitReason.STARTUP, reinit_reason_close=ReinitReason.NONE,
                coil_temp_est_C=20.0 + c, impact_velocity_open_m_s=0.4,
                impact_velocity_close_m_s=0.3))
        status = EcuStatus(self.mode, 13.5, 7.9, self.rpm, 3000.0,
                           tuple(m is not None for m in self.manual))
        return CycleReport(self.cycle, 0.0, tuple(reports), status)

    def count(self, kind: str) -> int:
        return sum(1 for c in self.calls if c[0] == kind)


# ------------------------------------------------------------------- bench-side tools

class Bench:
    """Builds bench frames with cantools + autosar-e2e (independent of the node's codec)
    and reads the ECU's frames back."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.counters = dict.fromkeys(BENCH_IDS, 0)
        self.rx_last_counter: dict[int, int] = {}

    def frame(self, name: str, values: dict | None = None, *, counter: int | None = None,
              crc_ok: bool = True, raw: dict | None = None) -> can.Message:
        m = DB.get_message_by_name(name)
        full = {s.name: s.raw_initial for s in m.signals}
        full.update(raw or {})
        if values:
            for k, v in values.items():
                s = m.get_signal_by_name(k)
                full[k] = v if s.choices else round((v - s.offset) / s.scale)
        if counter is None:
            counter = self.counters[m.frame_id]
            self.counters[m.frame_id] = (counter + 1) % 15
        full["E2E_CRC"], full["E2E_Counter"] = 0, counter
        data = bytearray(m.encode(full, scaling=False, strict=False))
        p01.e2e_p01_protect(data, m.frame_id, data_id_mode=p01.E2E_P01_DATAID_BOTH,
                            increment_counter=False)
        if not crc_ok:
            data[0] ^= 0x5A
        return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)

    def send(self, name: str, values: dict | None = None, **kw) -> None:
        self.bus.send(self.frame(name, values, **kw))

    def heartbeat(self, version: int = 1) -> None:
        self.send("BENCH_Heartbeat", {"HB_ProtocolVersion": version, "HB_BenchTime_s": 1.0})

    def op_point(self, rpm=6000.0, t_inj=3000.0, u=14.0, p=8.0, temp=20.0) -> None:
        self.send("BENCH_OpPointEngine", {"n_engine_rpm": rpm, "t_inj_us": t_inj})
        self.send("BENCH_OpPointEnv", {"U_supply_V": u, "p_gas_bar": p, "T_coil_degC": temp})

    def command(self, action: str, seq: int, target="all", stop="both", mode="off",
                strategy="dfp") -> None:
        self.send("BENCH_Command", {"CMD_Action": action, "CMD_SeqNo": seq, "CMD_Target": target,
                                    "CMD_Stop": stop, "CMD_Mode": mode, "CMD_Strategy": strategy})

    def read(self) -> list[tuple[str, dict]]:
        """Every ECU frame received so far, E2E- and sequence-checked, decoded."""
        out = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            m = DB.get_message_by_frame_id(msg.arbitration_id)
            assert m.senders == ["ECU"] and len(msg.data) == 8 and not msg.is_extended_id
            assert p01.e2e_p01_check(bytearray(msg.data), m.frame_id,
                                     data_id_mode=p01.E2E_P01_DATAID_BOTH), m.name
            counter, last = msg.data[1] & 0x0F, self.rx_last_counter.get(m.frame_id)
            assert last is None or counter == (last + 1) % 15, f"{m.name}: E2E counter not +1"
            self.rx_last_counter[m.frame_id] = counter
            out.append((m.name, m.decode(msg.data, decode_choices=True)))
        return out


def statuses(frames):
    return [v for n, v in frames if n == "ECU_Status"]


@pytest.fixture(scope="module")
def contract():
    return DbcContract(DBC_PATH)


@pytest.fixture
def rig(contract):
    """(node, ecu, bench) on a fresh virtual channel; the bench has sent an operating point
    and heartbeats so the node is running."""
    channel = f"node-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    bench_bus = can.Bus(interface="virtual", channel=channel)
    ecu = SpyEcu()
    node = CanNode(ecu, node_bus, contract=contract, clock="emulated")
    bench = Bench(bench_bus)
    bench.heartbeat()
    bench.op_point()
    node.advance(2)       # 40 ms: the next bench frames are not a flood
    yield node, ecu, bench
    node_bus.shutdown()
    bench_bus.shutdown()


def run(node, bench, cycles: int, heartbeat_every: int = 5, op_point: dict | None = None,
        ) -> list[tuple[str, dict]]:
    """Advance ``cycles`` like a bench: a heartbeat (and the operating point ``op_point``,
    if given) every ``heartbeat_every`` cycles (100 ms at 6000 rpm); returns the ECU frames."""
    frames = []
    for k in range(cycles):
        if heartbeat_every and k % heartbeat_every == 0:
            bench.heartbeat()
            if op_point is not None:
                bench.op_point(**op_point)
        node.advance(1)
        frames += bench.read()
    return frames


def accounted(node) -> bool:
    """Every received frame was either accepted or counted under exactly one reason."""
    return node.stats.frames_rx == node.stats.frames_accepted + sum(node.stats.rejected_total.values())


# ---------------------------------------------------------------------------- contract

def test_find_dbc_default_env_and_explicit(tmp_path, monkeypatch):
    assert find_dbc().samefile(DBC_PATH)          # the package data is the same file
    copy = tmp_path / "x.dbc"
    copy.write_text(DBC_PATH.read_text())
    monkeypatch.setenv("CNG_INJECTOR_DBC", str(copy))
    assert find_dbc() == copy
    assert find_dbc(DBC_PATH) == DBC_PATH
    with pytest.raises(FileNotFoundError, match="missing.dbc"):
        find_dbc(tmp_path / "missing.dbc")


def test_contract_specs_come_from_the_dbc(contract):
    hb = contract.by_name["BENCH_Heartbeat"]
    assert (hb.cycle_s, hb.timeout_s, hb.max_delta, hb.min_spacing_s) == (0.1, 0.5, 3, 0.025)
    cmd = contract.by_name["BENCH_Command"]
    assert (cmd.send_type, cmd.delay_s, cmd.max_delta, cmd.min_spacing_s) == ("Event", 0.05, 2, 0.05)
    assert contract.by_name["ECU_EnergyTrue"].emulator_only
    assert contract.protocol_version == 1
    assert all(spec.data_id == spec.frame_id for spec in contract.by_id.values())


def test_encode_clamps_and_protects(contract):
    data = contract.encode("ECU_Energy", {"Cylinder": 2, "W_open": 3.0, "W_close": -1.0}, 7)
    m = DB.get_message_by_name("ECU_Energy")
    assert p01.e2e_p01_check(bytearray(data), m.frame_id, data_id_mode=p01.E2E_P01_DATAID_BOTH)
    v = m.decode(data)
    assert (v["W_open"], v["W_close"], v["E2E_Counter"], v["Cylinder"]) == (1.0, 0.0, 7, 2)


# ------------------------------------------------------------------------- transmit

def test_per_injection_frames_in_order_with_values_and_counters(rig):
    node, ecu, bench = rig
    bench.read()
    frames = run(node, bench, 20)
    per_inj = [(n, v) for n, v in frames if n in ("ECU_PulsePattern", "ECU_Energy",
                                                  "ECU_EnergyTrue", "ECU_OptimiserState")]
    assert len(per_inj) == 20 * 4 * 4
    names = [n for n, _ in per_inj]
    assert names[:4] == ["ECU_PulsePattern", "ECU_Energy", "ECU_EnergyTrue", "ECU_OptimiserState"]
    cylinders = [v["Cylinder"] for n, v in per_inj if n == "ECU_OptimiserState"]
    assert cylinders[:8] == [1, 3, 4, 2, 1, 3, 4, 2]   # firing order
    for k in range(0, len(per_inj), 4):               # each group: one cylinder
        assert len({v["Cylinder"] for _, v in per_inj[k:k + 4]}) == 1
    pp = next(v for n, v in per_inj if n == "ECU_PulsePattern")
    assert (pp["t_p_o_us"], pp["t_b_o_us"], pp["t_p_c_us"], pp["t_b_c_us"]) == (310, 121, 205, 80)
    en = next(v for n, v in per_inj if n == "ECU_Energy")
    assert en["W_open"] == pytest.approx(1.5e-3, abs=1e-7) and en["W_close"] == pytest.approx(2.5e-3, abs=1e-7)
    tr = next(v for n, v in per_inj if n == "ECU_EnergyTrue")
    assert tr["W_open_true"] == pytest.approx(1.6e-3, abs=1e-7)
    os_ = [v for n, v in per_inj if n == "ECU_OptimiserState"]
    assert os_[0]["EngineCycle"] == 3 and os_[-1]["EngineCycle"] == 22
    assert (str(os_[0]["OptState_open"]), str(os_[0]["ReinitReason_open"])) == ("gradient", "startup")
    assert (os_[0]["Iter_open"], os_[0]["Iter_close"]) == (3, 4)
    # 80 frames per id went through the 0..14 counter wrap; Bench.read checked +1 each


def test_saturation_of_energies_iterations_and_cycle(rig):
    node, ecu, bench = rig
    ecu.w = (math.nan, 7.0, -1e-3, math.inf)
    ecu.iterations = (999, 256)
    ecu.cycle = 65536 + 9
    bench.read()
    frames = run(node, bench, 1)
    en = next(v for n, v in frames if n == "ECU_Energy")
    tr = next(v for n, v in frames if n == "ECU_EnergyTrue")
    os_ = next(v for n, v in frames if n == "ECU_OptimiserState")
    assert (en["W_open"], en["W_close"], tr["W_open_true"], tr["W_close_true"]) == (1.0, 1.0, 0.0, 1.0)
    assert (os_["Iter_open"], os_["Iter_close"], os_["EngineCycle"]) == (255, 255, 10)


def test_true_energy_can_be_switched_off(contract):
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb, \
            can.Bus(interface="virtual", channel=channel) as bb:
        node = CanNode(SpyEcu(), nb, contract=contract, clock="emulated", send_true_energy=False)
        bench = Bench(bb)
        node.advance(3)
        assert "ECU_EnergyTrue" not in {n for n, _ in bench.read()}


def test_cyclic_frames_follow_emulated_time(rig):
    node, ecu, bench = rig
    bench.read()
    frames = run(node, bench, 50, op_point={})    # 50 x 20 ms = 1 s at 6000 rpm
    count = {n: sum(1 for m, _ in frames if m == n) for n in
             ("ECU_Status", "ECU_CoilTemp", "ECU_RejectCounters")}
    assert count == {"ECU_Status": 10, "ECU_CoilTemp": 10, "ECU_RejectCounters": 2}
    pages = [v["RC_Page"] for n, v in frames if n == "ECU_RejectCounters"]
    assert {int(p.value) if hasattr(p, "value") else int(p) for p in pages} == {0, 1}
    coil = next(v for n, v in frames if n == "ECU_CoilTemp")
    assert [coil[f"T_coil_est_cyl{i}_degC"] for i in (1, 2, 3, 4)] == pytest.approx([21, 22, 23, 24])
    st_ = statuses(frames)[-1]
    assert str(st_["ST_EcuState"]) == "running" and str(st_["ST_Mode"]) == "closed_loop_2d"
    assert st_["U_supply_meas_V"] == pytest.approx(13.5) and st_["p_gas_meas_bar"] == pytest.approx(7.9)


def test_slow_engine_sends_each_cyclic_frame_once_per_cycle_not_a_burst(rig):
    node, ecu, bench = rig
    bench.op_point(rpm=200.0)                      # 0.6 s per engine cycle
    node.advance(1)
    assert ecu.rpm == 200.0
    bench.read()
    frames = run(node, bench, 3, heartbeat_every=1)
    assert sum(1 for n, _ in frames if n == "ECU_CoilTemp") == 3
    assert sum(1 for n, _ in frames if n == "ECU_PulsePattern") == 3 * 4
    assert node.emulated_time_s == pytest.approx(0.02 + 0.02 + 0.6 + 3 * 0.6)


# ------------------------------------------------------------------------ receive

def test_each_reject_reason_is_counted_once(rig):
    node, ecu, bench = rig
    hb_id = DB.get_message_by_name("BENCH_Heartbeat").frame_id
    good = bench.frame("BENCH_Heartbeat", {"HB_ProtocolVersion": 1})
    cases = [
        ("unknown_id", can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)),
        ("unknown_id", can.Message(arbitration_id=0x210, data=bytes(8), is_extended_id=False)),  # ECU id
        ("unknown_id", can.Message(arbitration_id=hb_id, data=good.data, is_extended_id=True)),
        ("unknown_id", can.Message(arbitration_id=hb_id, is_remote_frame=True, dlc=8,
                                   is_extended_id=False)),
        ("unknown_id", can.Message(arbitration_id=hb_id, data=bytes(good.data) + bytes(4),
                                   is_fd=True, is_extended_id=False)),
        ("length", can.Message(arbitration_id=hb_id, data=bytes(good.data)[:7], is_extended_id=False)),
        ("crc", bench.frame("BENCH_Heartbeat", crc_ok=False)),
        ("crc", bench.frame("BENCH_Heartbeat", counter=15)),          # counter 15 invalid
    ]
    before = dict(node.counters)
    for expected, msg in cases:
        assert node.handle_frame(msg) == expected
    want = dict(before)
    for expected, _ in cases:
        want[expected] += 1
    assert node.counters == want
    # counter: repeated, then jumped beyond E2EMaxDeltaCounter (3 for the heartbeat)
    node.advance(2)
    f1 = bench.frame("BENCH_Heartbeat")
    assert node.handle_frame(f1) is None
    node.advance(2)
    assert node.handle_frame(bench.frame("BENCH_Heartbeat", counter=f1.data[1] & 0x0F)) == "counter"
    node.advance(2)
    assert node.handle_frame(bench.frame("BENCH_Heartbeat", counter=((f1.data[1] & 0x0F) + 6) % 15)) == "counter"
    node.advance(2)   # resynchronised on the rejected but CRC-valid frame
    assert node.handle_frame(bench.frame("BENCH_Heartbeat", counter=((f1.data[1] & 0x0F) + 7) % 15)) is None
    bench.counters[hb_id] = ((f1.data[1] & 0x0F) + 8) % 15
    # out of range: rpm raw above 8000 rpm; enum value not in its table
    node.advance(2)
    assert node.handle_frame(bench.frame("BENCH_OpPointEngine", raw={"n_engine_rpm": 64001,
                                                                     "t_inj_us": 3000})) == "out_of_range"
    assert node.handle_frame(bench.frame("BENCH_ManualPattern", raw={"MP_Target": 6})) == "out_of_range"
    # flood: two heartbeats 20 ms apart (limit GenMsgCycleTime/4 = 25 ms)
    node.advance(2)
    assert node.handle_frame(bench.frame("BENCH_Heartbeat")) is None
    node.advance(1)
    assert node.handle_frame(bench.frame("BENCH_Heartbeat")) == "flood"
    assert node.counters["counter"] == before["counter"] + 2
    assert node.counters["out_of_range"] == before["out_of_range"] + 2
    assert node.counters["flood"] == before["flood"] + 1
    assert accounted(node)
    # visible on the bus: ECU_RejectCounters pages and the status flags
    bench.read()
    frames = run(node, bench, 50, op_point={})
    rc = {}
    for n, v in frames:
        if n == "ECU_RejectCounters":
            rc.update({k: int(x) for k, x in v.items() if k.startswith("RC_") and k != "RC_Page"})
    assert rc == {"RC_Crc": node.counters["crc"], "RC_Counter": node.counters["counter"],
                  "RC_Length": node.counters["length"], "RC_UnknownId": node.counters["unknown_id"],
                  "RC_OutOfRange": node.counters["out_of_range"], "RC_Flood": node.counters["flood"]}
    st_ = statuses(frames)[0]
    assert str(st_["ST_EcuState"]) == "degraded"
    assert str(st_["ST_F_FrameRejected"]) == "active"
    # the flags hold for 1 s and then clear
    frames = run(node, bench, 60, op_point={})
    last = statuses(frames)[-1]
    assert [str(last[f"ST_F_{f}"]) for f in ("CrcError", "CounterError", "FrameRejected")] == ["inactive"] * 3
    assert str(last["ST_EcuState"]) == "running"


def test_flags_are_live_within_one_second(rig):
    node, ecu, bench = rig
    node.handle_frame(bench.frame("BENCH_Heartbeat", crc_ok=False))
    node.handle_frame(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
    bench.read()
    frames = run(node, bench, 5)
    st_ = statuses(frames)[-1]
    assert str(st_["ST_F_CrcError"]) == "active" and str(st_["ST_F_FrameRejected"]) == "active"
    assert str(st_["ST_F_CounterError"]) == "inactive" and str(st_["ST_EcuState"]) == "degraded"


def test_counter_state_restarts_after_the_timeout(rig):
    node, ecu, bench = rig
    node.advance(2)
    f = bench.frame("BENCH_Command", {"CMD_Action": "none", "CMD_SeqNo": 9})
    assert node.handle_frame(f) is None
    node.advance(5)
    # within GenMsgTimeoutTime (1 s): a jump of 7 is rejected ...
    assert node.handle_frame(bench.frame("BENCH_Command", {"CMD_SeqNo": 9},
                                         counter=((f.data[1] & 15) + 7) % 15)) == "counter"
    run(node, bench, 60)   # 1.2 s without a command frame
    # ... after it, any CRC-valid counter is taken as the new start (a restarted bench)
    assert node.handle_frame(bench.frame("BENCH_Command", {"CMD_SeqNo": 10},
                                         counter=((f.data[1] & 15) + 3) % 15)) is None


def test_flood_of_10000_frames_per_second_for_2_seconds(rig):
    node, ecu, bench = rig
    run(node, bench, 5)
    cycles0, rx0 = ecu.cycle, node.stats.frames_rx
    commands0 = node.stats.commands
    seq = itertools.count(1)
    # 10 kHz for 2 s: 200 frames in each 20 ms cycle, heartbeats and commands with
    # correct E2E headers (the worst case: nothing but the rate is wrong)
    reports = 0
    for _ in range(100):
        for j in range(200):
            if j % 2:
                bench.heartbeat()
            else:
                bench.command("reinit", next(seq) % 256)
        reports += len(node.advance(1))
        bench.read()
    flood = node.stats.rejected_total["flood"]
    assert node.stats.frames_rx - rx0 == 20_000
    assert accounted(node)
    # the E2E counter advances too fast for the receiver's window on most frames: those
    # are "counter", the ones in sequence but too soon are "flood"
    assert node.stats.rejected_total["counter"] + flood > 19_000
    assert flood > 0
    # commands executed at most once per GenMsgDelayTime (50 ms): 2 s -> <= 41
    assert node.stats.commands - commands0 <= 41
    assert ecu.count("reinit") <= 41
    # the ECU kept running and never lost the heartbeat
    assert ecu.cycle - cycles0 == 100 and reports == 100
    assert not node.heartbeat_lost and ecu.count("safe") == 0


def test_flood_of_in_sequence_frames_is_counted_as_flood(rig):
    node, ecu, bench = rig
    run(node, bench, 3)
    rx0 = node.stats.frames_rx
    flood0 = node.counters["flood"]
    accepted0 = node.stats.frames_accepted
    for _ in range(100):               # 3 in-sequence heartbeats per 20 ms cycle
        for _ in range(3):
            node.handle_frame(bench.frame("BENCH_Heartbeat"))
        node.advance(1)
    assert node.stats.frames_rx - rx0 == 300
    accepted = node.stats.frames_accepted - accepted0
    assert accepted == 50               # one per 40 ms: the 20 ms cycles alternate
    assert node.counters["flood"] - flood0 == 250
    assert accounted(node)


def test_flood_check_uses_the_receive_timestamps_with_a_wall_clock(contract):
    """Frames that queued up while an engine cycle was computed keep their spacing."""
    channel = f"node-{uuid.uuid4().hex}"
    now = [1000.0]
    with can.Bus(interface="virtual", channel=channel) as nb, \
            can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as bb:
        node = CanNode(SpyEcu(), nb, contract=contract, clock=lambda: now[0])
        bench = Bench(bb)
        for t in (0.0, 0.1, 0.2, 0.21):   # the last one 10 ms after the third
            msg = bench.frame("BENCH_Heartbeat", {"HB_ProtocolVersion": 1})
            msg.timestamp = 5000.0 + t
            bb.send(msg)
        node.poll_once()                                  # all four handled at one instant
        assert node.counters["flood"] == 1 and node.stats.frames_accepted == 3
        # a receive clock that steps backwards falls back to the node's clock
        msg = bench.frame("BENCH_Heartbeat", {"HB_ProtocolVersion": 1})
        msg.timestamp = 10.0
        now[0] += 0.1
        bb.send(msg)
        node.poll_once()
        assert node.counters["flood"] == 1 and node.stats.frames_accepted == 4


def test_a_replayed_heartbeat_starves_the_real_one_and_the_ecu_goes_safe(rig):
    """Documents a consequence of the contract's resynchronisation rule: a CRC-valid
    frame replayed faster than the bench sends resets the counter state each time,
    so the bench's own heartbeats fail the counter check; the ECU then treats the
    bench as silent (fail-safe). (With a 4-bit counter and no freshness, a copy is
    also accepted whenever the bench's counter happens to be 1..3 behind it.) It
    recovers when the replay stops."""
    node, ecu, bench = rig
    replay = bench.frame("BENCH_Heartbeat", {"HB_ProtocolVersion": 1}, counter=7)
    bench.counters[DB.get_message_by_name("BENCH_Heartbeat").frame_id] = 12
    for k in range(30):
        for _ in range(3):
            assert node.handle_frame(replay) == "counter"
        if k % 5 == 0:   # the bench's heartbeats: counters 12, 13, 14, 0, 1, 2
            assert node.handle_frame(bench.frame("BENCH_Heartbeat",
                                                 {"HB_ProtocolVersion": 1})) == "counter"
        node.advance(1)
    assert node.heartbeat_lost and ecu.safe and node.stats.safe_state_entries == 1
    run(node, bench, 10, op_point={})
    assert not ecu.safe and not node.heartbeat_lost


# --------------------------------------------------------------------- reactions

def test_operating_point_applied_on_change_only(rig):
    node, ecu, bench = rig
    ops = [c[1] for c in ecu.calls if c[0] == "op"]
    assert OperatingPointCommand(n_engine_rpm=6000.0, t_inj_us=3000.0) in ops
    assert OperatingPointCommand(u_supply_V=14.0, p_gas_bar=8.0, T_coil_degC=20.0) in ops
    n = ecu.count("op")
    for _ in range(5):                 # the cyclic repetition changes nothing
        bench.op_point()
        node.advance(5)
    assert ecu.count("op") == n
    bench.op_point(rpm=4000.0)
    node.advance(5)
    assert ecu.calls[-1] == ("op", OperatingPointCommand(n_engine_rpm=4000.0))


def test_operating_point_refused_by_the_ecu_is_counted_and_kept(rig):
    node, ecu, bench = rig
    node.advance(5)
    bench.op_point(u=3.0)              # in the DBC range, below what the Ecu accepts
    node.advance(1)
    assert node.counters["out_of_range"] == 1 and accounted(node)
    assert all(c[1].u_supply_V != 3.0 for c in ecu.calls if c[0] == "op")


def test_operating_point_timeout_keeps_values_and_sets_flag(rig):
    node, ecu, bench = rig
    bench.read()
    frames = run(node, bench, 40)     # heartbeats only, no op point for 0.8 s
    st_ = statuses(frames)[-1]
    assert str(st_["ST_F_OpPointTimeout"]) == "active" and str(st_["ST_EcuState"]) == "degraded"
    assert ecu.rpm == 6000.0
    bench.op_point()
    frames = run(node, bench, 5)
    assert str(statuses(frames)[-1]["ST_F_OpPointTimeout"]) == "inactive"


def test_state_is_init_until_the_first_operating_point(contract):
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb, \
            can.Bus(interface="virtual", channel=channel) as bb:
        ecu = SpyEcu()
        node = CanNode(ecu, nb, contract=contract, clock="emulated")
        bench = Bench(bb)
        frames = run(node, bench, 10)
        assert {str(s["ST_EcuState"]) for s in statuses(frames)} == {"init"}
        assert ecu.cycle == 10              # runs the Ecu's own default point meanwhile
        bench.op_point()
        frames = run(node, bench, 10)
        assert str(statuses(frames)[-1]["ST_EcuState"]) == "running"


def test_engine_stop_and_restart(rig):
    node, ecu, bench = rig
    bench.op_point(rpm=0.0)
    node.advance(1)
    cycles = ecu.cycle
    node.advance(3)
    bench.read()
    frames = run(node, bench, 50, heartbeat_every=10, op_point={"rpm": 0.0})  # 50 idle ticks of 10 ms
    assert ecu.cycle == cycles and not node.engine_running
    assert not [n for n, _ in frames if n.startswith("ECU_PulsePattern")]
    assert len(statuses(frames)) == 5 and str(statuses(frames)[-1]["ST_EcuState"]) == "running"
    bench.op_point(rpm=100.0)          # refused by the Ecu: the engine stays stopped
    run(node, bench, 3, heartbeat_every=0)
    assert ecu.cycle == cycles and not node.engine_running and node.counters["out_of_range"] == 1
    bench.op_point(rpm=6000.0)
    run(node, bench, 3)
    assert ecu.cycle == cycles + 3 and node.engine_running


def test_commands_are_executed_and_acknowledged_at_once(rig):
    node, ecu, bench = rig
    node.advance(3)
    expectations = [
        (("reinit", 11, "cyl2", "opening"), "accepted", ("reinit", 2, "opening")),
        (("reinit", 12, "all", "both"), "accepted", ("reinit", None, None)),
        (("set_mode", 13, "all", "both", "table_only"), "accepted", ("mode", ControlMode.TABLE_ONLY)),
        (("set_mode", 14, "cyl1", "both", "off"), "rejected_invalid", None),
        (("none", 15), "accepted", None),
        (("clear_faults", 16), "accepted", None),
        (("set_strategy", 17, "cyl3", "closing", "off", "spsa"), "accepted",
         ("strategy", "spsa", 3, "closing")),
        (("set_strategy", 19, "all", "both", "off", "nelder_mead"), "accepted",
         ("strategy", "nelder_mead", None, None)),
    ]
    for k, (args, result, call) in enumerate(expectations):
        if k % 4 == 3:
            bench.heartbeat()             # the list outlasts the heartbeat timeout
        bench.read()
        n_calls = len(ecu.calls)
        bench.command(*args)
        node.poll_once()                  # no engine cycle needed for the acknowledge
        st_ = statuses(bench.read())
        assert len(st_) == 1, args
        assert (st_[0]["ST_CmdAckSeqNo"], str(st_[0]["ST_CmdAckResult"])) == (args[1], result)
        if call is not None:
            assert ecu.calls[n_calls:] == [call]
        else:
            assert ecu.calls[n_calls:] == []
        node.advance(3)                   # > GenMsgDelayTime
    frames = run(node, bench, 5)
    assert str(statuses(frames)[-1]["ST_Mode"]) == "table_only"
    coil = [v for n, v in frames if n == "ECU_CoilTemp"]
    assert coil and str(coil[-1]["OptStrategy"]) == "nelder_mead"


def test_a_strategy_waiting_for_its_libraries_is_acknowledged_at_once_and_switched_in_order(
        rig, monkeypatch):
    """A strategy whose libraries are still being imported (bayes: scikit-learn) is
    acknowledged ``accepted`` at once and switched between two engine cycles once they
    are, in the order the commands came; through a safe state (heartbeat lost) it
    waits, and is made once the safe state ends."""
    node, ecu, bench = rig
    loaded = {"bayes": False}
    monkeypatch.setattr("ecu_emulator.can_node.libraries_ready",
                        lambda name: loaded.get(name, True))
    node.advance(3)
    bench.read()
    bench.command("set_strategy", 31, strategy="bayes")
    node.poll_once()
    assert [str(st_["ST_CmdAckResult"]) for st_ in statuses(bench.read())] == ["accepted"]
    node.advance(3)                       # commands >= 50 ms apart (else: flood)
    bench.read()
    bench.command("set_strategy", 32, target="cyl2", strategy="spsa")   # behind it
    node.poll_once()
    assert [str(st_["ST_CmdAckResult"]) for st_ in statuses(bench.read())] == ["accepted"]
    run(node, bench, 5)
    assert [c for c in ecu.calls if c[0] == "strategy"] == []
    run(node, bench, 40, heartbeat_every=0)          # 800 ms without a heartbeat: safe
    assert ecu.safe
    loaded["bayes"] = True
    run(node, bench, 3, heartbeat_every=0)
    assert [c for c in ecu.calls if c[0] == "strategy"] == []     # not in the safe state
    run(node, bench, 5, heartbeat_every=1)            # the bench is back
    assert not ecu.safe
    assert [c for c in ecu.calls if c[0] == "strategy"] == [
        ("strategy", "bayes", None, None), ("strategy", "spsa", 2, None)]


def test_coil_temp_frame_reports_the_ecus_strategy_or_mixed(rig):
    node, ecu, bench = rig
    node.advance(3)
    for strategy, seen in (("spsa", "spsa"), ("mixed", "mixed"), ("dfp", "dfp")):
        ecu.strategy = strategy
        bench.read()                      # frames sent before the change
        coil = [v for n, v in run(node, bench, 6) if n == "ECU_CoilTemp"]
        assert coil and {str(v["OptStrategy"]) for v in coil} == {seen}


def test_node_refuses_a_contract_whose_strategies_are_not_the_registry(contract, monkeypatch):
    from ecu_emulator.controller.strategies import STRATEGIES
    monkeypatch.setitem(STRATEGIES, "cmaes", STRATEGIES["spsa"])     # one the DBC lacks
    with can.Bus(interface="virtual", channel=f"node-{uuid.uuid4().hex}") as bus:
        with pytest.raises(ContractError, match="cmaes"):
            CanNode(SpyEcu(), bus, contract=contract, clock="emulated")


def test_unknown_strategy_value_is_counted_and_rejected_never_applied(rig):
    node, ecu, bench = rig
    node.advance(3)
    bench.read()
    n_calls = len(ecu.calls)
    for raw in (4, 9, 15):               # CMD_Strategy has 4 bits; 0..3 are in its table
        assert node.handle_frame(bench.frame("BENCH_Command", raw={
            "CMD_Action": 4, "CMD_SeqNo": 30 + raw, "CMD_Strategy": raw})) == "out_of_range"
        node.advance(3)
        st_ = statuses(bench.read())
        assert (st_[0]["ST_CmdAckSeqNo"], str(st_[0]["ST_CmdAckResult"])) == (30 + raw,
                                                                             "rejected_invalid")
    assert node.counters["out_of_range"] == 3 and ecu.calls[n_calls:] == []
    assert ecu.strategy == "dfp"


def test_acknowledge_status_respects_the_minimum_spacing(rig):
    node, ecu, bench = rig
    node.advance(3)
    bench.read()
    bench.command("none", 1)
    node.poll_once()
    assert len(statuses(bench.read())) == 1
    node.handle_frame(bench.frame("BENCH_Command", raw={"CMD_Action": 7, "CMD_SeqNo": 2}))
    # out of range -> counted and acknowledged rejected_invalid, though 0 ms after the last
    node.poll_once()
    assert statuses(bench.read()) == []                      # 0 ms after the last event
    node.advance(3)                                          # 60 ms later
    st_ = statuses(bench.read())
    assert (st_[0]["ST_CmdAckSeqNo"], str(st_[0]["ST_CmdAckResult"])) == (2, "rejected_invalid")
    assert node.counters["out_of_range"] == 1


def test_manual_pattern_fence_accepts_safe_and_rejects_unsafe(rig):
    node, ecu, bench = rig
    node.advance(3)
    bench.send("BENCH_ManualPattern", {"MP_Target": "cyl3", "MP_Enable": "on", "MP_t_p_o_us": 300,
                                       "MP_t_b_o_us": 150, "MP_t_p_c_us": 220, "MP_t_b_c_us": 90})
    bench.command("none", 21)
    node.poll_once()
    st_ = statuses(bench.read())[-1]
    assert (st_["ST_CmdAckSeqNo"], str(st_["ST_CmdAckResult"])) == (21, "accepted")
    assert ecu.manual[2] == PulsePatternUs(300, 150, 220, 90)
    frames = run(node, bench, 5)
    applied = [v for n, v in frames if n == "ECU_PulsePattern" and v["Cylinder"] == 3][-1]
    assert (applied["t_b_o_us"], applied["t_b_c_us"]) == (150, 90)
    assert str(statuses(frames)[-1]["ST_F_ManualOverride"]) == "active"
    assert str(statuses(frames)[-1]["ST_Mode"]) == "mixed"
    # unsafe: never applied, counted, acknowledged rejected_invalid through the fence
    bench.send("BENCH_ManualPattern", {"MP_Target": "cyl3", "MP_Enable": "on", "MP_t_p_o_us": 300,
                                       "MP_t_b_o_us": 1500, "MP_t_p_c_us": 220, "MP_t_b_c_us": 90})
    bench.command("none", 22)
    node.poll_once()
    st_ = statuses(bench.read())[-1]
    assert (st_["ST_CmdAckSeqNo"], str(st_["ST_CmdAckResult"])) == (22, "rejected_invalid")
    assert node.counters["out_of_range"] == 1 and accounted(node)
    frames = run(node, bench, 3)
    widths = {v["t_b_o_us"] for n, v in frames if n == "ECU_PulsePattern"}
    assert 1500 not in widths and ecu.manual[2].t_b_o_us == 150
    # the next fence without a pattern in between: plain accepted
    bench.command("none", 23)
    node.poll_once()
    assert str(statuses(bench.read())[-1]["ST_CmdAckResult"]) == "accepted"
    # off ends the override
    node.advance(3)
    bench.send("BENCH_ManualPattern", {"MP_Target": "cyl3", "MP_Enable": "off"})
    bench.command("none", 24)
    node.advance(2)
    assert ecu.manual[2] is None
    assert str(statuses(bench.read())[-1]["ST_F_ManualOverride"]) == "inactive"


def test_heartbeat_loss_enters_safe_state_and_recovery(rig):
    node, ecu, bench = rig
    run(node, bench, 5)
    bench.send("BENCH_ManualPattern", {"MP_Target": "all", "MP_Enable": "on", "MP_t_p_o_us": 300,
                                       "MP_t_b_o_us": 150, "MP_t_p_c_us": 220, "MP_t_b_c_us": 90})
    node.advance(1)
    assert all(ecu.manual)
    bench.read()
    frames = run(node, bench, 30, heartbeat_every=0)     # bench silent for 600 ms
    assert ecu.calls.count(("safe", "heartbeat_lost")) == 1 and ecu.safe
    assert node.in_safe_state and not any(ecu.manual)
    st_ = statuses(frames)[-1]
    assert str(st_["ST_EcuState"]) == "safe_state" and str(st_["ST_F_HeartbeatLost"]) == "active"
    assert str(st_["ST_F_ManualOverride"]) == "inactive"
    assert ecu.cycle > 30                              # the engine keeps running
    # commands that change control are refused in the safe state; manual patterns too
    bench.command("reinit", 31)
    node.poll_once()
    assert str(statuses(bench.read())[-1]["ST_CmdAckResult"]) == "rejected_state"
    node.advance(3)
    bench.send("BENCH_ManualPattern", {"MP_Target": "cyl1", "MP_Enable": "on", "MP_t_p_o_us": 300,
                                       "MP_t_b_o_us": 150, "MP_t_p_c_us": 220, "MP_t_b_c_us": 90})
    bench.command("none", 32)
    node.poll_once()
    assert str(statuses(bench.read())[-1]["ST_CmdAckResult"]) == "rejected_state"
    assert not any(ecu.manual)
    # the bench comes back
    frames = run(node, bench, 10, op_point={})
    assert ecu.calls[-1] == ("leave",) or ("leave",) in ecu.calls
    assert not ecu.safe and not node.in_safe_state
    assert str(statuses(frames)[-1]["ST_EcuState"]) == "running"
    assert node.stats.safe_state_entries == 1


def test_a_long_engine_cycle_is_not_a_lost_heartbeat(contract):
    """On a loaded host one cycle can take longer than the heartbeat timeout; the
    heartbeats that arrived meanwhile are handled before the timeout is judged, and
    the cyclic frames keep the bench-facing rate."""
    channel = f"node-{uuid.uuid4().hex}"
    now = [100.0]
    with can.Bus(interface="virtual", channel=channel) as nb, \
            can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as bb:
        bench = Bench(bb)

        def beat():
            msg = bench.frame("BENCH_Heartbeat", {"HB_ProtocolVersion": 1})
            msg.timestamp = now[0]
            bb.send(msg)

        class SlowEcu(SpyEcu):
            def step(self):
                for _ in range(4):      # 0.8 s of wall-clock per engine cycle
                    now[0] += 0.2
                    beat()
                return super().step()

        ecu = SlowEcu()
        node = CanNode(ecu, nb, contract=contract, clock=lambda: now[0])
        beat()
        node.advance(5)
        assert ecu.cycle == 5 and not node.heartbeat_lost and ecu.count("safe") == 0
        assert node.counters["flood"] == 0
        # 5 x 20 ms of engine time took 4 s: the status still comes once per cycle
        # (not once per 100 ms of engine time), so the bench does not time out
        sent = []
        while (msg := bb.recv(timeout=0)) is not None:
            sent.append(DB.get_message_by_frame_id(msg.arbitration_id).name)
        assert sent.count("ECU_Status") >= 5 and sent.count("ECU_CoilTemp") >= 5


def test_heartbeat_missing_from_start_up_is_a_loss(contract):
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb:
        ecu = SpyEcu()
        node = CanNode(ecu, nb, contract=contract, clock="emulated")
        node.advance(24)
        assert not ecu.safe
        node.advance(2)
        assert ecu.safe and node.heartbeat_lost


def test_protocol_mismatch_is_a_safe_state(rig):
    node, ecu, bench = rig
    bench.read()
    frames = run(node, bench, 5)
    bench.heartbeat(version=2)
    node.advance(5)
    frames = bench.read()
    assert ("safe", "protocol_mismatch") in ecu.calls
    st_ = statuses(frames)[-1]
    assert str(st_["ST_F_ProtocolMismatch"]) == "active" and str(st_["ST_EcuState"]) == "safe_state"
    run(node, bench, 5)
    assert not ecu.safe


# ------------------------------------------------------------------------------ fuzz

def _frames_strategy():
    names = [m.name for m in DB.messages if m.senders == ["BENCH"]]
    random_frame = st.builds(
        lambda fid, data, ext: can.Message(arbitration_id=fid, data=data, is_extended_id=ext),
        st.one_of(st.sampled_from(sorted(BENCH_IDS)), st.integers(0, 0x7FF)),
        st.binary(min_size=0, max_size=8), st.booleans())
    # frames with a valid E2E header and random payload bits: these reach the range checks
    def protected(name, payload, counter):
        m = DB.get_message_by_name(name)
        data = bytearray(payload)
        data[1] = (data[1] & 0xF0) | counter
        p01.e2e_p01_protect(data, m.frame_id, data_id_mode=p01.E2E_P01_DATAID_BOTH,
                            increment_counter=False)
        return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)
    valid_header = st.builds(protected, st.sampled_from(names),
                             st.binary(min_size=8, max_size=8), st.integers(0, 14))
    return st.lists(st.tuples(st.one_of(random_frame, valid_header), st.booleans()),
                    min_size=1, max_size=40)


def _fuzz(node, frames):
    for msg, tick in frames:
        reason = node.handle_frame(msg)
        assert reason in (None, *REJECT_REASONS)
        if tick:
            node.advance(1)
    assert accounted(node)
    assert all(0 <= v < 65536 for v in node.counters.values())


@pytest.fixture(scope="module")
def fuzz_rig(contract):
    channel = f"fuzz-{uuid.uuid4().hex}"
    nb = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    ecu = SpyEcu()
    node = CanNode(ecu, nb, contract=contract, clock="emulated")
    yield node, ecu
    nb.shutdown()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=_frames_strategy())
def test_fuzz_random_frames_node_survives_and_counts_every_rejection(fuzz_rig, frames):
    node, ecu = fuzz_rig
    cycles = ecu.cycle
    _fuzz(node, frames)
    node.advance(1)
    assert ecu.cycle >= cycles + 1 or not node.engine_running
    # never an unsafe pattern
    assert all(m is None or max(m.t_b_o_us, m.t_b_c_us) <= SpyEcu.max_width_us for m in ecu.manual)


# -------------------------------------------------------------------------- run loop

def test_run_fast_stops_after_max_cycles_and_on_stop_event(contract):
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb:
        ecu = SpyEcu()
        node = CanNode(ecu, nb, contract=contract)
        stats = node.run(threading.Event(), speed=None, max_cycles=25)
        assert stats.cycles == 25 and ecu.cycle == 25
        stop = threading.Event()
        stop.set()
        assert node.run(stop, speed=None).cycles == 25


def test_run_paced_follows_engine_speed(contract):
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb:
        ecu = SpyEcu()
        node = CanNode(ecu, nb, contract=contract)
        node.run(threading.Event(), speed=20.0, max_cycles=10)   # 10 x 20 ms / 20 = 10 ms
        assert ecu.cycle == 10
        assert node.emulated_time_s == pytest.approx(0.2)


# ------------------------------------------------------------------- with the real Ecu

@pytest.fixture(scope="module")
def real_fuzz_rig(contract):
    from ecu_emulator.ecu import Ecu
    channel = f"fuzz-real-{uuid.uuid4().hex}"
    nb = can.Bus(interface="virtual", channel=channel)
    ecu = Ecu(seed=1)
    node = CanNode(ecu, nb, contract=contract, clock="emulated")
    yield node, ecu
    nb.shutdown()


@needs_ecu
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=_frames_strategy())
def test_fuzz_with_the_real_ecu(real_fuzz_rig, frames):
    node, ecu = real_fuzz_rig
    _fuzz(node, frames[:10])
    before = node.stats.cycles
    node.advance(1)
    assert node.stats.cycles == before + (1 if node.engine_running else 0)


@needs_ecu
def test_real_ecu_unsafe_manual_pattern_is_never_applied(contract):
    from ecu_emulator.ecu import Ecu
    channel = f"node-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as nb, \
            can.Bus(interface="virtual", channel=channel) as bb:
        ecu = Ecu(seed=0)
        node = CanNode(ecu, nb, contract=contract, clock="emulated")
        bench = Bench(bb)
        bench.heartbeat()
        node.advance(2)
        bench.read()
        # the widest brake pulse the DBC can carry is far outside any safe limit
        bench.send("BENCH_ManualPattern", {"MP_Target": "cyl1", "MP_Enable": "on",
                                           "MP_t_p_o_us": 100, "MP_t_b_o_us": 2047,
                                           "MP_t_p_c_us": 100, "MP_t_b_c_us": 2047})
        bench.command("none", 5)
        node.poll_once()
        assert str(statuses(bench.read())[-1]["ST_CmdAckResult"]) == "rejected_invalid"
        assert node.counters["out_of_range"] == 1
        frames = run(node, bench, 3)
        assert all(v["t_b_o_us"] != 2047 for n, v in frames if n == "ECU_PulsePattern")
        assert all(str(v["OptState_open"]) != "manual" for n, v in frames if n == "ECU_OptimiserState")
