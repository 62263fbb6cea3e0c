"""The steppable four-cylinder ECU, end to end on the plant (no mocks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_emulator.ecu import Ecu, EcuConfig, ScatterSpec
from ecu_emulator.plant import simulate_batch
from ecu_emulator.plant.temperature import coil_temperature_C
from ecu_emulator.ecu_types import (ControlMode, CycleReport, OperatingPointCommand,
                                    OptimiserState, PulsePatternUs, ReinitReason,
                                    UnsafePatternError)


def run(ecu: Ecu, n: int) -> list[CycleReport]:
    return [ecu.step() for _ in range(n)]


def cyl(report: CycleReport, c: int):
    return next(cr for cr in report.cylinders if cr.cylinder == c)


@pytest.fixture(scope="module")
def warm():
    """An ECU after 30 cycles at the default operating point (shared,
    read-only use), without the key-on diagnostic: its first event fires no
    brake, the reference the reduction is measured against."""
    ecu = Ecu(EcuConfig(key_on_diagnostic=False), seed=3)
    reports = run(ecu, 30)
    return ecu, reports


def test_cycle_structure_firing_order_and_period(warm):
    ecu, reports = warm
    r = reports[-1]
    assert [cr.cylinder for cr in r.cylinders] == [1, 3, 4, 2]
    assert ecu.cycle_period_s == pytest.approx(0.04)          # 3000 rpm
    assert r.cycle == 29 and r.t_s == pytest.approx(29 * 0.04)
    assert len({(cr.pattern.t_p_o_us, cr.pattern.t_b_o_us) for cr in r.cylinders}) == 4
    assert r.status.mode is ControlMode.CLOSED_LOOP_2D and not r.status.safe_state
    first = reports[0]
    assert all(cr.pattern.t_b_o_us == 0 and cr.pattern.t_b_c_us == 0 for cr in first.cylinders)
    assert any("startup" in d for d in first.decisions)


def no_brake_energies(ecu: Ecu, c: int) -> tuple[float, float]:
    """True (Eq. 15) energies of cylinder ``c`` without brakes at its true
    operating point (opening, closing)."""
    op = ecu.true_operating_point(c)
    tr = simulate_batch([ecu.plants[c - 1]], [op],
                        [ecu.drive_pattern(PulsePatternUs(0.0, 0.0, 0.0, 0.0))])[0]
    s = tr.summary(ecu.controller(c).config.window)
    return s.w_pole, s.w_seat


def first_event_ratios(ecu: Ecu) -> np.ndarray:
    """One cycle; per cylinder and stop its true energy over no brake's
    (and every stop fired a brake)."""
    nb = {c: no_brake_energies(ecu, c) for c in range(1, ecu.n_cylinders + 1)}
    r = ecu.step()
    out = []
    for cr in r.cylinders:
        assert cr.pattern.t_b_o_us > 0 and cr.pattern.t_b_c_us > 0
        out.append((cr.w_open_true / nb[cr.cylinder][0], cr.w_close_true / nb[cr.cylinder][1]))
    return np.array(out)


@pytest.mark.parametrize("seed", [4, 7])
def test_first_event_at_a_new_point_is_braked_below_no_brake(seed):
    """On scattered injectors the first event after key-on and the first
    after a 12 -> 13.5 V step are braked from the predicted onsets and cost
    less than no brake on every stop (before: the start fired no brake, and
    the step's first opening cost 1.6x no brake on average, seed 0)."""
    ecu = Ecu(seed=seed)
    assert all(t is not None for t in ecu.key_on_temps_C)
    start = first_event_ratios(ecu)
    assert np.all(start < 1.0) and np.mean(start) < 0.3
    run(ecu, 24)
    ecu.set_operating_point(OperatingPointCommand(u_supply_V=13.5))
    step = first_event_ratios(ecu)
    assert np.all(step < 1.0) and np.mean(step) < 0.1


def test_key_on_gives_each_coils_resistance():
    """The key-on diagnostic's equivalent temperatures follow each coil's
    true resistance (a +-10 % scatter is +-25 K), not the sensor."""
    ecu = Ecu(seed=4)
    coil = ecu.controllers[0].nominal.coil
    for i, t in enumerate(ecu.key_on_temps_C):
        r = ecu.plants[i].coil.resistance_ohm(ecu.true_operating_point(i + 1).coil_temp_C)
        assert t == pytest.approx(coil_temperature_C(r, 1.0, coil), abs=3.0)
    assert Ecu(EcuConfig(key_on_diagnostic=False), seed=4).key_on_temps_C == (None,) * 4


def test_scatter_is_seeded():
    a, b, c = Ecu(seed=1), Ecu(seed=1), Ecu(seed=2)
    assert a.plants == b.plants and a.plants != c.plants
    r20 = [p.coil.r20_ohm for p in a.plants]
    assert len(set(r20)) == 4 and all(abs(r / 4.6 - 1) <= 0.1 for r in r20)


def test_closed_loop_suppresses_bouncing_at_both_stops(warm):
    _, reports = warm
    for c in (1, 2, 3, 4):
        first = cyl(reports[0], c)                            # no brake
        late = [cyl(r, c) for r in reports[-10:]]
        w_o = np.median([x.w_open_true for x in late])
        w_c = np.median([x.w_close_true for x in late])
        assert w_o < first.w_open_true / 10 and w_c < first.w_close_true / 10
        # The observer's Eq. 16 energies track the true Eq. 15 ones: within 10 % without
        # brake (W ~ 5e-3, measured within 7 % on seeds 3-5), and the controller's
        # input shows the reduction too. Near zero it cannot be compared: its noise
        # floor there (a few 1e-5, closing biased up by ~1.5e-5) exceeds W_true (~1e-5).
        assert first.w_open == pytest.approx(first.w_open_true, rel=0.1)
        assert first.w_close == pytest.approx(first.w_close_true, rel=0.1)
        assert np.median([x.w_open for x in late]) < first.w_open / 10
        assert np.median([x.w_close for x in late]) < first.w_close / 10


def test_converges_after_a_supply_step():
    ecu = Ecu(seed=5)
    run(ecu, 15)
    ecu.set_operating_point(OperatingPointCommand(u_supply_V=13.5))
    after = run(ecu, 15)
    assert any("supply_voltage" in d for d in after[0].decisions)   # reinit before firing
    for c in (1, 2, 3, 4):
        rows = [cyl(r, c) for r in after]
        assert rows[0].reinit_reason_open is ReinitReason.SUPPLY_VOLTAGE
        # no brake at 13.5 V for reference: W ~ 5e-3 (open), ~1e-2 (close)
        assert np.median([x.w_open_true for x in rows[-8:]]) < 5e-4
        assert np.median([x.w_close_true for x in rows[-8:]]) < 1e-3


def test_forced_reinit_restarts_from_the_table():
    ecu = Ecu(seed=6)
    run(ecu, 12)
    ctrl = ecu.controller(2)
    expected = ctrl.table.base_pattern(ctrl.op_measured, "opening", ctrl.onset_s("opening"))
    def closing_state():
        snap = ctrl.optimiser("closing").snapshot()
        return snap.state, snap.next_y, snap.y_j, snap.k, snap.j, snap.iteration, snap.passes
    closing_before = closing_state()
    ecu.request_reinit(2, "opening")
    assert closing_state() == closing_before  # the other stop is left alone
    # pre-initialisation: the optimiser's offset from the table is zero again
    assert ctrl.optimiser("opening").snapshot().next_y == (0.0, 0.0)
    assert ctrl.optimiser("opening").iteration == 0
    r = ecu.step()
    c2 = cyl(r, 2)
    # the table's base values (they move by a few us with this cycle's readings)
    assert (c2.pattern.t_p_o_us, c2.pattern.t_b_o_us) == pytest.approx(tuple(expected * 1e6),
                                                                       abs=5.0)
    assert c2.reinit_reason_open is ReinitReason.BENCH_REQUEST
    assert c2.reinit_reason_close is not ReinitReason.BENCH_REQUEST
    assert any("cyl2 reinit opening: bench_request" in d for d in r.decisions)
    assert [d for d in ecu.decisions if d.reinit][-1].reason == "bench_request"
    with pytest.raises(ValueError, match="stop"):
        ecu.request_reinit(2, "sideways")
    with pytest.raises(ValueError, match="cylinder"):
        ecu.request_reinit(5)


def test_mode_changes_take_effect():
    ecu = Ecu(seed=7)
    run(ecu, 3)
    ecu.set_mode(ControlMode.OFF)
    r = ecu.step()
    assert all(cr.pattern.t_b_o_us == 0 and cr.pattern.t_b_c_us == 0 for cr in r.cylinders)
    assert all(cr.state_open is OptimiserState.OFF for cr in r.cylinders)
    assert r.status.mode is ControlMode.OFF
    ecu.set_mode(ControlMode.TABLE_ONLY)
    r1, r2 = ecu.step(), ecu.step()
    assert all(cr.state_close is OptimiserState.TABLE_ONLY for cr in r2.cylinders)
    assert cyl(r1, 1).pattern.t_b_o_us > 0
    ecu.set_mode(ControlMode.CLOSED_LOOP_1D)
    rows = [cyl(r, 4) for r in run(ecu, 8)]
    assert len({round(x.pattern.t_b_o_us, 6) for x in rows}) == 1     # width held
    assert len({round(x.pattern.t_p_o_us, 6) for x in rows}) > 1      # position searched


def test_manual_override_obeyed_and_rejected_outside_limits():
    ecu = Ecu(seed=8)
    run(ecu, 2)
    lim = ecu.safe_limits_us(3)
    manual = PulsePatternUs(1500.0, 150.0, 900.0, 300.0)
    ecu.set_manual_pattern(3, manual)
    r = ecu.step()
    assert cyl(r, 3).pattern == manual and cyl(r, 3).state_open is OptimiserState.MANUAL
    assert r.status.manual_override == (False, False, True, False)
    assert cyl(r, 1).pattern != manual
    bad = PulsePatternUs(lim["t_p_o_us"][1] + 10.0, 150.0, 900.0, 300.0)
    with pytest.raises(UnsafePatternError, match="t_p_o_us"):
        ecu.set_manual_pattern(None, bad)
    assert ecu.step().status.manual_override == (False, False, True, False)   # nothing changed
    ecu.set_manual_pattern(None, None)
    r = ecu.step()
    assert not any(r.status.manual_override)
    assert cyl(r, 3).reinit_reason_open is ReinitReason.BENCH_REQUEST


def test_safe_state_fires_the_table_and_refuses_commands():
    ecu = Ecu(seed=9)
    run(ecu, 5)
    ecu.enter_safe_state("heartbeat lost")
    r = ecu.step()
    assert r.status.safe_state and any("heartbeat lost" in d for d in r.decisions)
    assert all(cr.state_open is OptimiserState.TABLE_ONLY for cr in r.cylinders)
    with pytest.raises(RuntimeError):
        ecu.request_reinit()
    with pytest.raises(RuntimeError):
        ecu.set_mode(ControlMode.OFF)
    with pytest.raises(RuntimeError):
        ecu.set_manual_pattern(1, PulsePatternUs(1500.0, 150.0, 900.0, 300.0))
    ecu.leave_safe_state()
    r = ecu.step()
    assert not r.status.safe_state
    assert all(cr.reinit_reason_open is ReinitReason.FAULT for cr in r.cylinders)


def test_operating_point_validation_names_the_field():
    ecu = Ecu(seed=0)
    with pytest.raises(ValueError, match="p_gas_bar"):
        ecu.set_operating_point(OperatingPointCommand(p_gas_bar=40.0))
    with pytest.raises(ValueError, match="u_supply_V"):
        ecu.set_operating_point(OperatingPointCommand(u_supply_V=math.nan))
    with pytest.raises(ValueError, match="t_inj_us"):
        ecu.set_operating_point(OperatingPointCommand(t_inj_us=19000.0, n_engine_rpm=6000.0))
    ecu.set_operating_point(OperatingPointCommand(n_engine_rpm=6000.0, t_inj_us=3000.0))
    assert ecu.cycle_period_s == pytest.approx(0.02)
    assert ecu.safe_limits_us(1)["t_p_o_us"][1] < 3000.0


def test_same_seed_same_run():
    a, b = Ecu(seed=11), Ecu(seed=11)
    ra, rb = run(a, 4), run(b, 4)
    assert [r.cylinders for r in ra] == [r.cylinders for r in rb]


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 1000), u=st.floats(10.0, 16.0), p=st.floats(6.0, 11.0),
       ripple=st.floats(0.0, 0.02))
def test_patterns_stay_inside_the_safe_limits_under_noise(seed, u, p, ripple):
    ecu = Ecu(EcuConfig(gas_ripple_rel=ripple, scatter=ScatterSpec(0.1, 0.05, 0.1)), seed=seed)
    for k in range(10):
        if k == 4:
            ecu.set_operating_point(OperatingPointCommand(u_supply_V=u, p_gas_bar=p))
        r = ecu.step()
        for cr in r.cylinders:
            ecu.controller(cr.cylinder).limits.check(cr.pattern)


def _energy_after_first_event(seed: int, mode: ControlMode, step: bool, n: int = 25) -> float:
    """True energy (Eq. 15, both stops, all cylinders) of ``n`` cycles after
    the first event, from key-on or from a 12 -> 13.5 V step 30 cycles in."""
    ecu = Ecu(EcuConfig(mode=mode), seed=seed)
    if step:
        run(ecu, 30)
        ecu.set_operating_point(OperatingPointCommand(u_supply_V=13.5))
    reports = run(ecu, n)
    return sum(cr.w_open_true + cr.w_close_true for r in reports[1:] for cr in r.cylinders)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("step, limit", [(False, 2.0), (True, 1.2)])
def test_closed_loop_costs_little_more_than_the_table_where_the_table_is_right(seed, step, limit):
    """On scattered injectors whose table is nearly right (seeds 0 and 1),
    the closed loop's probes, trials and holds cost at most ``limit`` x the
    table alone's energy over the same cycles (same seed: same plants,
    ripple and noise). With the earlier tuning (symmetric 5 us probes, steps
    of 15 us toward the cliff, a spiked first reading taken as the base)
    these were 4.8-5.3x at key-on and 2.5-3.5x after the step."""
    closed = _energy_after_first_event(seed, ControlMode.CLOSED_LOOP_2D, step)
    table = _energy_after_first_event(seed, ControlMode.TABLE_ONLY, step)
    assert closed <= limit * table
