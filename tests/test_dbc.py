"""The CAN contract in dbc/cng_injector.dbc: structure, documentation, codecs, E2E, bus load.

The E2E and alive-counter tests exercise ``cng_contract`` (the one
implementation both sides use) against the text of dbc/README.md; the test
vectors in dbc/e2e_vectors.csv are checked against a CRC-8 written here.

Fast: everything here runs in a few seconds (the C compile is the slowest part).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import cantools
import canmatrix.formats
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cng_contract import (
    AliveCounter,
    Contract,
    ContractError,
    e2e_check,
    e2e_protect,
    message_attr,
)
from cng_contract.enums import ENUM_SIGNALS
from scripts_module import load_script

REPO = Path(__file__).resolve().parent.parent
DBC_PATH = REPO / "dbc" / "cng_injector.dbc"
BUS_LOAD_PATH = REPO / "scripts" / "bus_load.py"
VECTORS_PATH = REPO / "dbc" / "e2e_vectors.csv"
MAKE_VECTORS_PATH = REPO / "scripts" / "make_e2e_vectors.py"

NODES = {"ECU", "BENCH"}
# Non-enum signals that are pure numbers (CRC, counters, sequence numbers,
# indices, versions): an empty unit is correct for them. Everything else must
# carry a unit; dimensionless physical quantities use "-".
UNITLESS = {
    "E2E_CRC", "E2E_Counter", "CMD_SeqNo", "HB_ProtocolVersion", "ST_CmdAckSeqNo",
    "Cylinder", "EngineCycle", "Iter_open", "Iter_close",
    "RC_Crc", "RC_Counter", "RC_Length", "RC_UnknownId", "RC_OutOfRange", "RC_Flood",
}
SEND_TYPES = {"Cyclic", "Event", "CyclicAndEvent"}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH), strict=True)


@pytest.fixture(scope="module")
def cm():
    return canmatrix.formats.loadp_flat(str(DBC_PATH))


_attr = message_attr   # message attribute, default and enum labels resolved


def _initial(signal):
    """Physical initial value (cantools gives enum signals their label instead)."""
    return signal.raw_initial * signal.scale + signal.offset


def _raw_limits(signal):
    """Raw integer range [lo, hi] of the physical range [minimum, maximum]."""
    lo = math.ceil((signal.minimum - signal.offset) / signal.scale - 1e-9)
    hi = math.floor((signal.maximum - signal.offset) / signal.scale + 1e-9)
    return lo, hi


# --------------------------------------------------------------------------- structure

def test_loads_strict_classic_can_500k(db):
    assert db.dbc.attributes["Baudrate"].value == 500_000
    assert {node.name for node in db.nodes} == NODES
    assert len(db.messages) >= 10
    for m in db.messages:
        assert m.length == 8, m.name
        assert not m.is_extended_frame and not m.is_fd, m.name
        assert 0 <= m.frame_id <= 0x7FF, m.name
        assert len(m.senders) == 1 and m.senders[0] in NODES, m.name
        prefix = m.name.split("_", 1)[0]
        assert prefix == m.senders[0], f"{m.name}: name prefix must be its sender"
        for s in m.signals:
            assert s.receivers == [next(iter(NODES - {m.senders[0]}))], (m.name, s.name)
            assert s.byte_order == "little_endian" and not s.is_signed, (m.name, s.name)


def test_required_messages_present(db):
    names = {m.name for m in db.messages}
    assert {"BENCH_Command", "BENCH_Heartbeat", "BENCH_ManualPattern", "BENCH_OpPointEngine",
            "BENCH_OpPointEnv", "ECU_Status", "ECU_PulsePattern", "ECU_Energy",
            "ECU_EnergyTrue", "ECU_OptimiserState", "ECU_CoilTemp",
            "ECU_RejectCounters"} <= names
    hb = db.get_message_by_name("BENCH_Heartbeat")
    assert hb.cycle_time == 100


def test_priorities_bench_commands_before_reports(db):
    bench = [m.frame_id for m in db.messages if m.senders == ["BENCH"]]
    ecu = [m.frame_id for m in db.messages if m.senders == ["ECU"]]
    assert max(bench) < min(ecu)
    command = db.get_message_by_name("BENCH_Command").frame_id
    assert command == min(bench) == min(m.frame_id for m in db.messages)
    # ECU status (fault flags, acknowledge) outranks the per-injection reports,
    # which outrank the slow cyclic diagnostics.
    status = db.get_message_by_name("ECU_Status").frame_id
    per_injection = [m.frame_id for m in db.messages if _attr(db, m, "EventTrigger") == "PerInjection"]
    slow = [db.get_message_by_name(n).frame_id for n in ("ECU_CoilTemp", "ECU_RejectCounters")]
    assert status < min(per_injection) and max(per_injection) < min(slow)


def test_canmatrix_agrees_with_cantools(db, cm):
    cm_frames = {f.name: f for f in cm.frames}
    assert set(cm_frames) == {m.name for m in db.messages}
    for m in db.messages:
        f = cm_frames[m.name]
        assert f.arbitration_id.id == m.frame_id and not f.arbitration_id.extended, m.name
        assert f.size == m.length, m.name
        assert (f.cycle_time or None) == m.cycle_time, m.name
        assert f.attributes.get("GenMsgSendType") == m.send_type, m.name
        cm_signals = {s.name: s for s in f.signals}
        assert set(cm_signals) == {s.name for s in m.signals}, m.name
        for s in m.signals:
            c = cm_signals[s.name]
            where = (m.name, s.name)
            assert (c.start_bit, c.size) == (s.start, s.length), where
            assert c.is_little_endian == (s.byte_order == "little_endian"), where
            assert c.is_signed == s.is_signed, where
            assert float(c.factor) == pytest.approx(s.scale, rel=1e-12), where
            assert float(c.offset) == pytest.approx(s.offset, rel=1e-12), where
            assert float(c.min) == pytest.approx(s.minimum, rel=1e-12), where
            assert float(c.max) == pytest.approx(s.maximum, rel=1e-12), where
            assert c.unit == (s.unit or ""), where
            assert float(c.initial_value) == pytest.approx(_initial(s), rel=1e-9, abs=1e-12), where
            assert {int(k): v for k, v in c.values.items()} == \
                {int(k): str(v) for k, v in (s.choices or {}).items()}, where
            if s.is_multiplexer:
                assert c.multiplex == "Multiplexor", where
            elif s.multiplexer_ids:
                assert [c.multiplex] == s.multiplexer_ids, where


# ------------------------------------------------------------------------ documentation

def test_every_message_has_cycle_time_or_event_send_type(db):
    for m in db.messages:
        assert "GenMsgSendType" in m.dbc.attributes, f"{m.name}: send type must be explicit"
        assert m.send_type in SEND_TYPES, m.name
        assert m.comment, m.name
        if m.send_type in ("Cyclic", "CyclicAndEvent"):
            assert m.cycle_time and m.cycle_time > 0, m.name
        else:
            assert not m.cycle_time, m.name
        if m.send_type in ("Event", "CyclicAndEvent"):
            trigger = _attr(db, m, "EventTrigger")
            assert trigger != "None", m.name
            # every event message has a bounded rate: per injection or a minimum spacing
            assert trigger == "PerInjection" or _attr(db, m, "GenMsgDelayTime") > 0, m.name
        if m.senders == ["BENCH"]:
            assert _attr(db, m, "GenMsgTimeoutTime") > 0, f"{m.name}: ECU needs a timeout"


def test_every_signal_documented_with_unit_range_scaling_initial(db):
    for m in db.messages:
        for s in m.signals:
            where = (m.name, s.name)
            assert s.comment and len(s.comment) > 10, where
            assert s.minimum is not None and s.maximum is not None and s.minimum < s.maximum, where
            assert s.scale > 0, where
            if s.choices is None and s.name not in UNITLESS:
                assert s.unit, f"{where}: needs a unit"
            if s.choices is not None or s.name in UNITLESS:
                assert s.scale == 1 and s.offset == 0, where
            assert "GenSigStartValue" in s.dbc.attributes, f"{where}: initial value must be explicit"
            assert s.raw_initial is not None, where
            assert s.minimum - 1e-9 <= _initial(s) <= s.maximum + 1e-9, where
            lo, hi = _raw_limits(s)
            assert 0 <= lo <= s.raw_initial <= hi <= 2 ** s.length - 1, f"{where}: range not encodable"


def test_enumerations_have_value_tables(db):
    for m in db.messages:
        for s in m.signals:
            if s.choices is None:
                continue
            lo, hi = _raw_limits(s)
            assert set(s.choices) == set(range(lo, hi + 1)), \
                f"{m.name}.{s.name}: value table must name exactly the values in range"
            assert s.raw_initial in s.choices
            labels = [str(v) for v in s.choices.values()]
            assert len(set(labels)) == len(labels)
    opt = db.get_message_by_name("ECU_OptimiserState").get_signal_by_name("OptState_open")
    assert [str(opt.choices[k]) for k in sorted(opt.choices)] == [
        "idle", "pre_init", "gradient", "line_search", "converged", "reinit", "one_d",
        "table_only", "off", "manual"]
    reason = db.get_message_by_name("ECU_OptimiserState").get_signal_by_name("ReinitReason_open")
    assert [str(reason.choices[k]) for k in sorted(reason.choices)] == [
        "none", "startup", "supply_voltage", "gas_pressure", "coil_temperature",
        "engine_speed", "bench_request", "fault"]


def test_true_energies_are_separate_and_emulator_only(db):
    obs = db.get_message_by_name("ECU_Energy")
    true = db.get_message_by_name("ECU_EnergyTrue")
    assert {s.name for s in obs.signals} >= {"W_open", "W_close"}
    assert {s.name for s in true.signals} >= {"W_open_true", "W_close_true"}
    assert _attr(db, true, "EmulatorOnly") == "Yes"
    assert all(_attr(db, m, "EmulatorOnly") == "No" for m in db.messages if m is not true)
    for name in ("W_open", "W_close"):
        a, b = obs.get_signal_by_name(name), true.get_signal_by_name(name + "_true")
        assert (a.length, a.scale, a.minimum, a.maximum) == (b.length, b.scale, b.minimum, b.maximum)
        assert a.scale <= 1e-6 and a.maximum >= 1.0


# ----------------------------------------------------------------------------- codecs

def _signal_strategy(s):
    """Physical values in the DBC range (raw integers for enums and counters)."""
    lo, hi = _raw_limits(s)
    if s.choices is not None or (s.scale == 1 and s.offset == 0):
        return st.integers(lo, hi)
    return st.floats(s.minimum, s.maximum, allow_nan=False, allow_infinity=False)


def _pages(message):
    """Signal-name sets that can be encoded together: one per multiplexer value."""
    plain = [s.name for s in message.signals if not s.multiplexer_ids and not s.is_multiplexer]
    muxes = [s for s in message.signals if s.is_multiplexer]
    if not muxes:
        return [(None, None, plain)]
    (mux,) = muxes
    return [(mux.name, value, plain + [mux.name] +
             [s.name for s in message.signals if s.multiplexer_ids == [value]])
            for value in sorted(mux.choices)]


CASES = [(m.name, mux, value, names)
         for m in cantools.database.load_file(str(DBC_PATH), strict=True).messages
         for mux, value, names in _pages(m)]


@pytest.mark.parametrize("name,mux,mux_value,names", CASES,
                         ids=[f"{c[0]}{'' if c[1] is None else f'[{c[2]}]'}" for c in CASES])
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_encode_decode_round_trip(db, name, mux, mux_value, names, data):
    message = db.get_message_by_name(name)
    values = {}
    for signal_name in names:
        s = message.get_signal_by_name(signal_name)
        values[signal_name] = mux_value if signal_name == mux else data.draw(_signal_strategy(s), signal_name)
    frame = message.encode(values, strict=True)
    assert len(frame) == 8
    decoded = message.decode(frame, decode_choices=False)
    assert set(decoded) == set(values)
    for signal_name, value in values.items():
        s = message.get_signal_by_name(signal_name)
        assert decoded[signal_name] == pytest.approx(value, abs=s.scale / 2 * (1 + 1e-9) + 1e-12), signal_name


def test_initial_values_encode(db):
    for m in db.messages:
        for mux, value, names in _pages(m):
            values = {n: _initial(m.get_signal_by_name(n)) for n in names}
            if mux is not None:
                values[mux] = value
            assert len(m.encode(values, strict=True)) == 8


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_generated_c_source_compiles(tmp_path):
    gen = subprocess.run(
        [sys.executable, "-m", "cantools", "generate_c_source", str(DBC_PATH), "-o", str(tmp_path)],
        capture_output=True, text=True, timeout=120)
    assert gen.returncode == 0, gen.stderr
    sources = sorted(tmp_path.glob("*.c"))
    assert [p.name for p in sources] == ["cng_injector.c"]
    cc = subprocess.run(
        ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-c", str(sources[0]),
         "-I", str(tmp_path), "-o", str(tmp_path / "cng_injector.o")],
        capture_output=True, text=True, timeout=120)
    assert cc.returncode == 0, cc.stderr


# -------------------------------------------------------------------------------- E2E
# The convention of dbc/README.md: AUTOSAR E2E Profile 1A via the autosar-e2e
# package (e2e.p01, DATAID_BOTH, CRC in byte 0, counter in bits 8..11), Data ID
# from the E2EDataID attribute, and the receiver's alive-counter rule below.

def _data_id(db, message):
    return _attr(db, message, "E2EDataID")


def protect(db, message, values, counter):
    """Sender side: encode, put ``counter`` (0..14) in E2E_Counter, fill E2E_CRC."""
    frame = bytearray(message.encode({**values, "E2E_CRC": 0, "E2E_Counter": counter}, strict=True))
    e2e_protect(frame, _data_id(db, message))
    return bytes(frame)


def crc_ok(db, message, frame):
    """Receiver side, first step: CRC (and counter != 15) check."""
    return len(frame) == 8 and e2e_check(frame, _data_id(db, message))


def _sample_values(message):
    values = {}
    for _, _, names in _pages(message)[:1]:
        for n in names:
            s = message.get_signal_by_name(n)
            lo, hi = _raw_limits(s)
            values[n] = (lo + (hi - lo) // 3) * s.scale + s.offset
    return {k: v for k, v in values.items() if k not in ("E2E_CRC", "E2E_Counter")}


def test_e2e_accepts_correct_frames_and_counter_wraps(db):
    for m in db.messages:
        values = _sample_values(m)
        check = AliveCounter(_attr(db, m, "E2EMaxDeltaCounter"))
        for k in range(40):  # wraps 14 -> 0 twice
            frame = protect(db, m, values, k % 15)
            assert frame[1] & 0x0F == k % 15
            assert crc_ok(db, m, frame), m.name
            assert check.accept(frame[1] & 0x0F), (m.name, k)
            decoded = m.decode(frame, decode_choices=False)
            assert decoded["E2E_CRC"] == frame[0] and decoded["E2E_Counter"] == k % 15


def test_e2e_detects_every_single_bit_flip(db):
    for m in db.messages:
        frame = protect(db, m, _sample_values(m), 5)
        for bit in range(64):
            bad = bytearray(frame)
            bad[bit // 8] ^= 1 << (bit % 8)
            assert not crc_ok(db, m, bytes(bad)), (m.name, bit)


def test_e2e_detects_wrong_counter(db):
    m = db.get_message_by_name("BENCH_Command")
    values = _sample_values(m)
    frame = bytearray(protect(db, m, values, 3))
    # counter altered without a new CRC
    tampered = bytearray(frame)
    tampered[1] = (tampered[1] & 0xF0) | 4
    assert not crc_ok(db, m, bytes(tampered))
    # counter 15 is invalid in Profile 1 even with a matching CRC
    invalid = bytearray(frame)
    invalid[1] |= 0x0F
    e2e_protect(invalid, _data_id(db, m))
    assert not crc_ok(db, m, bytes(invalid))
    # CRC-valid frames with a repeated or out-of-sequence counter: replay / loss
    check = AliveCounter(_attr(db, m, "E2EMaxDeltaCounter"))
    assert check.accept(3)
    assert not check.accept(3)            # repeated frame
    assert check.accept(4)                # resynchronised, in sequence
    assert check.accept(6)                # one frame lost: within E2EMaxDeltaCounter = 2
    assert not check.accept(12)           # too many lost / out of order
    assert check.accept(13)
    assert not check.accept(11)           # old frame replayed (delta 13)


def test_e2e_frame_of_one_id_never_passes_as_another(db):
    # CRC-8 is linear, so checking one payload per counter value covers every payload.
    for a, b in itertools.permutations(db.messages, 2):
        for counter in range(15):
            frame = bytearray(8)
            frame[1] = counter
            e2e_protect(frame, _data_id(db, a))
            assert not e2e_check(frame, _data_id(db, b)), (a.name, b.name, counter)


def test_e2e_header_and_data_ids(db):
    ids = []
    for m in db.messages:
        crc, counter = m.get_signal_by_name("E2E_CRC"), m.get_signal_by_name("E2E_Counter")
        assert (crc.start, crc.length) == (0, 8) and (counter.start, counter.length) == (8, 4)
        assert (counter.minimum, counter.maximum) == (0, 14)
        assert _attr(db, m, "E2EProfile") == "P01A"
        assert _attr(db, m, "E2EDataID") == m.frame_id
        assert 1 <= _attr(db, m, "E2EMaxDeltaCounter") <= 14
        ids.append(_attr(db, m, "E2EDataID"))
    assert len(set(ids)) == len(ids)


# ------------------------------------------------------------------ alive counter rule
# dbc/README.md, receiver step 4: delta = (counter - last) % 15 accepted if
# 1 <= delta <= E2EMaxDeltaCounter; every CRC-valid frame becomes the new last;
# the first frame (start, or after the timeout) is accepted as is.

@pytest.mark.parametrize("max_delta,counters,accepted", [
    (1, [5, 6, 7, 8], [True, True, True, True]),              # first as is, then +1
    (1, [13, 14, 0, 1], [True, True, True, True]),            # the wrap 14 -> 0 is +1
    (1, [3, 3, 4], [True, False, True]),                      # repeated, then resynchronised
    (2, [3, 5, 8, 9], [True, True, False, True]),             # +2 ok (one lost), +3 not, then +1
    (2, [14, 1, 2], [True, True, True]),                      # +2 across the wrap (14 -> 1)
    (3, [0, 14], [True, False]),                              # old frame replayed: delta 14
    (3, [7, 7, 7], [True, False, False]),                     # a stuck counter stays rejected
    (14, [0, 14, 13], [True, True, True]),                    # every delta 1..14 allowed
])
def test_alive_counter_follows_the_readme(max_delta, counters, accepted):
    check = AliveCounter(max_delta)
    assert [check.accept(c) for c in counters] == accepted


@settings(max_examples=200, deadline=None)
@given(max_delta=st.integers(1, 14), start=st.integers(0, 14),
       steps=st.lists(st.integers(1, 14), min_size=1, max_size=40))
def test_alive_counter_accepts_exactly_the_steps_up_to_max_delta(max_delta, start, steps):
    check = AliveCounter(max_delta)
    assert check.accept(start)           # first frame: accepted as is
    counter = start
    for step in steps:
        counter = (counter + step) % 15
        assert check.accept(counter) == (step <= max_delta), (counter, step)
    assert not check.accept(counter)     # the same counter again: repeated
    check.reset()                        # start-up / timeout: anything goes
    assert check.accept(counter)


# ------------------------------------------------------------------------ E2E vectors

def crc8_0x1d(data: bytes) -> int:
    """CRC-8 as dbc/README.md states it, written here independently of autosar-e2e:
    polynomial 0x1D, MSB first, start value 0x00, no final XOR."""
    crc = 0x00
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _vectors():
    with VECTORS_PATH.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return [(int(r["frame_id"], 16), bytes.fromhex(r["payload_hex"])) for r in rows]


def test_readme_worked_example_and_crc8_reference():
    # the worked example of dbc/README.md: BENCH_Heartbeat, Data ID 0x0110
    assert crc8_0x1d(bytes([0x10, 0x01, 0x10, 0, 0, 0, 0, 0, 0])) == 0xF8
    assert crc8_0x1d(b"") == 0x00 and crc8_0x1d(b"\x10") == 0xCD   # step 1 of the example


def test_e2e_vectors_verify_under_an_independent_crc8(db):
    vectors = _vectors()
    assert vectors
    for frame_id, payload in vectors:
        m = db.get_message_by_frame_id(frame_id)
        where = (m.name, payload.hex())
        assert len(payload) == 8, where
        data_id = _attr(db, m, "E2EDataID")
        assert payload[0] == crc8_0x1d(bytes([data_id & 0xFF, data_id >> 8]) + payload[1:]), where
        assert payload[1] & 0x0F != 15, where
        m.decode(payload, decode_choices=False)        # a frame of this message
        # the README's old statement (start 0xFF, final XOR 0xFF) does not hold
        assert payload[0] != crc8_start_ff_xor_ff(bytes([data_id & 0xFF, data_id >> 8]) + payload[1:])


def crc8_start_ff_xor_ff(data: bytes) -> int:
    """``Crc_CalculateCRC8`` on its own (start 0xFF, final XOR 0xFF): what profile 1A is not."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_e2e_vectors_cover_every_message_page_and_the_wrap(db):
    by_id: dict[int, list[bytes]] = {}
    for frame_id, payload in _vectors():
        by_id.setdefault(frame_id, []).append(payload)
    assert set(by_id) == {m.frame_id for m in db.messages}
    for m in db.messages:
        frames = by_id[m.frame_id]
        assert len(frames) >= 2, m.name
        counters = [f[1] & 0x0F for f in frames]
        assert any(a == 14 and b == 0 for a, b in zip(counters, counters[1:])), m.name
        muxes = [s for s in m.signals if s.is_multiplexer]
        if muxes:
            pages = {m.decode(f, decode_choices=False)[muxes[0].name] for f in frames}
            assert pages == set(muxes[0].choices), m.name


def test_e2e_vectors_regenerate_identically(tmp_path):
    out = tmp_path / "vectors.csv"
    run = subprocess.run([sys.executable, str(MAKE_VECTORS_PATH), "--out", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert out.read_bytes() == VECTORS_PATH.read_bytes()


# ----------------------------------------------------------------- contract module

def test_enumerations_are_the_dbc_value_tables(db):
    for enum, signals in ENUM_SIGNALS.items():
        for message, signal in signals:
            choices = db.get_message_by_name(message).get_signal_by_name(signal).choices
            assert {int(k): str(v) for k, v in choices.items()} == \
                {int(e): e.name.lower() for e in enum}, (enum.__name__, signal)


def test_strategy_value_tables_are_the_ecus_strategy_registry(db):
    """One list: CMD_Strategy names every strategy of the registry, in its order, and
    nothing else; OptStrategy the same plus mixed."""
    from cng_contract import SearchStrategy, StatusStrategy
    from ecu_emulator.controller.strategies import STRATEGIES

    def labels(message, signal):
        choices = db.get_message_by_name(message).get_signal_by_name(signal).choices
        return [str(choices[k]) for k in sorted(choices)]
    assert labels("BENCH_Command", "CMD_Strategy") == list(STRATEGIES)
    assert labels("ECU_CoilTemp", "OptStrategy") == [*STRATEGIES, "mixed"]
    assert [s.label for s in SearchStrategy] == list(STRATEGIES)
    assert [s.label for s in StatusStrategy] == [*STRATEGIES, "mixed"]
    assert "set_strategy" in labels("BENCH_Command", "CMD_Action")


def test_set_strategy_round_trip_and_unknown_values_refused():
    from cng_contract import BENCH_POLICY, ECU_POLICY, SearchStrategy
    ecu, bench = Contract(DBC_PATH, policy=ECU_POLICY), Contract(DBC_PATH, policy=BENCH_POLICY)
    spec = ecu.by_name["BENCH_Command"]
    for s in SearchStrategy:
        frame = bench.encode("BENCH_Command", {"CMD_Action": "set_strategy", "CMD_SeqNo": 7,
                                               "CMD_Target": "cyl2", "CMD_Stop": "closing",
                                               "CMD_Strategy": s.label}, 3)
        raw, _ = ecu.decode(spec, frame)
        assert raw is not None and (raw["CMD_Action"], raw["CMD_Strategy"]) == (4, int(s))
        labels, _ = bench.decode(spec, frame)
        assert labels is not None
        assert (labels["CMD_Action"], labels["CMD_Strategy"], labels["CMD_Target"],
                labels["CMD_Stop"]) == ("set_strategy", s.label, "cyl2", "closing")
    with pytest.raises(ContractError, match="CMD_Strategy must be one of"):
        bench.encode("BENCH_Command", {"CMD_Action": "set_strategy", "CMD_Strategy": "cmaes"}, 0)
    for raw_value in range(len(SearchStrategy), 16):       # the rest of the 4 bits
        bad = bytearray(frame)
        bad[4] = (bad[4] & 0xF0) | raw_value                # CMD_Strategy: bits 32..35
        e2e_protect(bad, spec.data_id)
        values, why = ecu.decode(spec, bytes(bad))
        assert values is None and "CMD_Strategy" in why
    coil = bench.encode("ECU_CoilTemp", {"OptStrategy": "mixed"}, 0)
    decoded, _ = bench.decode(bench.by_name["ECU_CoilTemp"], coil)
    assert decoded is not None and decoded["OptStrategy"] == "mixed"


#: The layout of the two messages set_strategy touched, as ProtocolVersion 1 had it
#: before: signal -> (start bit, length, raw maximum).
V1_LAYOUT = {
    "BENCH_Command": {"CMD_Action": (12, 4, 3), "CMD_SeqNo": (16, 8, 255), "CMD_Target": (24, 3, 4),
                      "CMD_Stop": (27, 2, 2), "CMD_Mode": (29, 3, 3)},
    "ECU_CoilTemp": {f"T_coil_est_cyl{i}_degC": (4 + 12 * i, 12, 2400) for i in range(1, 5)},
}


def test_set_strategy_needs_no_protocol_version_bump(db):
    """Backward compatible, so ProtocolVersion stays 1: every old signal keeps its bits
    and range (CMD_Action only gains a value), the new signals sit in bits that were
    reserved (sent as 0, ignored on receipt) and their 0 is the initial value, so an
    old bench's frame decodes as before plus CMD_Strategy dfp, which only set_strategy
    reads; and set_strategy (4) is above an old ECU's CMD_Action maximum, which counts
    the frame out_of_range and acknowledges it rejected_invalid."""
    assert int(db.dbc.attributes["ProtocolVersion"].value) == 1
    new = {"BENCH_Command": "CMD_Strategy", "ECU_CoilTemp": "OptStrategy"}
    for name, old in V1_LAYOUT.items():
        m = db.get_message_by_name(name)
        used = set()
        for sig, (start, length, hi) in old.items():
            s = m.get_signal_by_name(sig)
            lo_now, hi_now = _raw_limits(s)
            assert (s.start, s.length) == (start, length) and lo_now == 0, sig
            assert hi_now == (4 if sig == "CMD_Action" else hi), sig
            used |= set(range(start, start + length))
        s = m.get_signal_by_name(new[name])
        assert not used & set(range(s.start, s.start + s.length)), s.name
        assert s.raw_initial == 0 and str(s.choices[0]) == "dfp"
        assert {x.name for x in m.signals} == set(old) | {new[name], "E2E_CRC", "E2E_Counter"}
    action = db.get_message_by_name("BENCH_Command").get_signal_by_name("CMD_Action")
    assert {str(v): int(k) for k, v in action.choices.items()}["set_strategy"] \
        > V1_LAYOUT["BENCH_Command"]["CMD_Action"][2]


def test_contract_refuses_a_dbc_whose_value_table_differs(tmp_path):
    text = DBC_PATH.read_text(encoding="ascii")
    changed = text.replace('VAL_ 531 OptState_open 9 "manual"', 'VAL_ 531 OptState_open 9 "manual_x"')
    assert changed != text
    path = tmp_path / "changed.dbc"
    path.write_text(changed, encoding="ascii")
    with pytest.raises(ContractError, match="OptState_open"):
        Contract(path)


def test_policies_one_codec_clamp_or_raise_raw_or_labels():
    from cng_contract import BENCH_POLICY, ECU_POLICY
    ecu, bench = Contract(DBC_PATH, policy=ECU_POLICY), Contract(DBC_PATH, policy=BENCH_POLICY)
    values = {"Cylinder": 2, "W_open": 3.0, "W_close": float("nan")}
    frame = ecu.encode("ECU_Energy", values, 7)               # clamped: 1, NaN -> initial
    decoded, why = bench.decode(bench.by_name["ECU_Energy"], frame)
    assert why == "" and decoded["W_open"] == 1.0 and decoded["Cylinder"] == 2
    with pytest.raises(ContractError, match=r"W_open = 3 outside \[0, 1\]"):
        bench.encode("ECU_Energy", values, 7)
    for contract in (ecu, bench):
        with pytest.raises(ContractError, match="no signal"):
            contract.encode("ECU_Energy", {"W_opn": 0.5}, 0)
        with pytest.raises(ContractError, match="CMD_Mode must be one of"):
            contract.encode("BENCH_Command", {"CMD_Mode": "turbo"}, 0)
    cmd = bench.encode("BENCH_Command", {"CMD_Action": "set_mode", "CMD_Mode": "table_only",
                                         "CMD_SeqNo": 9}, 14)
    spec = ecu.by_name["BENCH_Command"]
    assert ecu.decode(spec, cmd)[0]["CMD_Mode"] == 3
    assert bench.decode(spec, cmd)[0]["CMD_Mode"] == "table_only"
    bad = bytearray(cmd)
    bad[3] = 0xFF                                  # CMD_Target 7, CMD_Stop 3, CMD_Mode 7
    e2e_protect(bad, spec.data_id)
    assert ecu.decode(spec, bytes(bad))[0] is None


# --------------------------------------------------------------------------- bus load

def _bus_load_module():
    """scripts/bus_load.py as a module."""
    return load_script("bus_load")


def test_frame_bits_formula():
    bl = _bus_load_module()
    assert bl.frame_bits_worst_case(8) == 135
    assert bl.frame_bits_worst_case(0) == 55


def test_bus_load_at_6000_rpm_4_cylinders_within_30_percent():
    bl = _bus_load_module()
    result = bl.compute_bus_load(DBC_PATH, rpm=6000, cylinders=4, bitrate=500_000)
    assert result["ok"] and result["total_load"] <= 0.30
    by_name = {m["name"]: m for m in result["messages"]}
    assert by_name["ECU_PulsePattern"]["rate_hz"] == pytest.approx(4 * 6000 / 120)
    assert by_name["BENCH_Heartbeat"]["rate_hz"] == pytest.approx(10)
    assert sum(m["bits_per_s"] for m in result["messages"]) == pytest.approx(result["total_bits_per_s"])
    real = bl.compute_bus_load(DBC_PATH, rpm=6000, cylinders=4, include_emulator_only=False)
    assert "ECU_EnergyTrue" not in {m["name"] for m in real["messages"]}
    assert real["total_load"] < result["total_load"]


def test_bus_load_cli(tmp_path):
    out = tmp_path / "load.json"
    ok = subprocess.run([sys.executable, str(BUS_LOAD_PATH), "--rpm", "6000", "--cylinders", "4",
                         "--bitrate", "500000", "--out", str(out)],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert "TOTAL" in ok.stdout
    assert json.loads(out.read_text())["ok"] is True
    over = subprocess.run([sys.executable, str(BUS_LOAD_PATH), "--bitrate", "125000"],
                          capture_output=True, text=True, timeout=60)
    assert over.returncode == 1
    bad = subprocess.run([sys.executable, str(BUS_LOAD_PATH), "--dbc", str(tmp_path / "missing.dbc")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "not found" in bad.stderr and "Traceback" not in bad.stderr



def test_wheel_ships_the_dbc_and_both_packages_find_it_there(tmp_path, monkeypatch):
    """A non-editable install (a wheel, as on a bench PC or a CI runner) has no
    ``dbc/`` folder beside the packages: ``cng_contract``, the one owner of the
    contract, carries it as package data, byte for byte the repository's file,
    and both sides load it from there; the bench imports nothing of the emulator."""
    from setuptools import build_meta

    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for pkg in ("cng_contract", "ecu_emulator", "bench_tool", "dbc"):
        shutil.copytree(REPO / pkg, src / pkg, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp_path / "wheel").mkdir()
    monkeypatch.chdir(src)                      # the build backend works in the cwd
    wheel_name = build_meta.build_wheel(str(tmp_path / "wheel"))
    site = tmp_path / "site"
    with zipfile.ZipFile(tmp_path / "wheel" / wheel_name) as whl:
        names = whl.namelist()
        whl.extractall(site)
    packaged = site / "cng_contract" / "data" / "cng_injector.dbc"
    assert packaged.read_bytes() == DBC_PATH.read_bytes()
    assert [n for n in names if n.endswith(".dbc")] == ["cng_contract/data/cng_injector.dbc"]
    env = {k: v for k, v in os.environ.items() if k != "CNG_INJECTOR_DBC"}
    env["PYTHONPATH"] = str(site)
    code = ("import sys, can, bench_tool.client as b; "
            "print(not any(m.startswith('ecu_emulator') for m in sys.modules)); "
            "bus = can.Bus(interface='virtual', channel='wheel'); "
            "c = b.BenchClient(bus, heartbeat=False); print(c.contract.path); c.close(); "
            "import ecu_emulator.can_node as e; print(e.DbcContract().path)")
    found = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                           capture_output=True, text=True, check=True).stdout.split()
    assert found == ["True", str(packaged), str(packaged)]
