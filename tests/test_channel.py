"""One cylinder's controller: safe limits, table, modes, manual override."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_emulator.controller.channel import (BaseTable, ChannelConfig, CylinderController,
                                             SafeLimits, default_table_path)
from ecu_emulator.controller.acquisition import Acquisition
from ecu_emulator.controller.lookup_table import LookupTable, LUTGrid
from ecu_emulator.ecu import ScatterSpec, key_on_traces
from ecu_emulator.plant import OperatingPoint, default_injector
from ecu_emulator.plant.temperature import coil_temperature_C
from ecu_emulator.ecu_types import (ControlMode, OptimiserState, PulsePatternUs, ReinitReason,
                                    UnsafePatternError)

US = 1e-6
OP = (12.0, 9.3, 58.7)
LIMITS = SafeLimits.from_window(4.5e-3, 3.5e-3)


def small_table() -> BaseTable:
    """A constant table: opening 250 us after a 1.2 ms lift-off, closing
    180 us after a 0.8 ms release (the default injector's numbers)."""
    g = LUTGrid((10.0, 16.0), (6.0, 11.0), (0.0, 120.0))
    rel = LookupTable.constant(250e-6, 300e-6, 180e-6, 550e-6, grid=g)
    ons = LookupTable.constant(1.2e-3, 0.0, 0.8e-3, 0.0, grid=g, learning_rate=1.0,
                               max_deviation_s=None)
    return BaseTable(rel, ons)


def controller(mode=ControlMode.CLOSED_LOOP_2D) -> CylinderController:
    return controller_with(mode=mode)


def controller_with(mode=ControlMode.CLOSED_LOOP_2D, strategy: str = "dfp") -> CylinderController:
    """A controller past its first (no-brake) event, with ``strategy``."""
    c = CylinderController(1, small_table(), LIMITS, OP, mode=mode,
                           config=ChannelConfig(strategy=strategy))
    c.next_pattern()
    c.tell_energies(5e-3, 1e-2)        # the first (no-brake) event
    return c


def inside(p: PulsePatternUs, lim: SafeLimits = LIMITS) -> bool:
    return lim.contains(p)


# ------------------------------------------------------------ safe limits

def test_box_keeps_brakes_inside_the_window_and_off_the_edges():
    t_inj, rec = 4.5e-3, 3.5e-3
    lim = SafeLimits.from_window(t_inj, rec)
    lo_po, hi_po = lim.t_p_o
    assert lo_po >= 100 * US                              # not on the switch-on edge
    assert hi_po + lim.t_b_o[1] <= t_inj - 100 * US       # ends before switch-off
    assert lim.t_b_o[0] == 0.0 and lim.t_b_c[0] == 0.0    # no negative widths
    assert lim.t_p_c[0] >= 100 * US
    assert lim.t_p_c[1] + lim.t_b_c[1] <= rec - 1.0e-3     # the needle rests before the end
    d = lim.as_us_dict()
    assert set(d) == {"t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us"}


def test_check_names_the_coordinate():
    ok = PulsePatternUs(1400, 300, 950, 550)
    LIMITS.check(ok)
    with pytest.raises(UnsafePatternError, match="t_b_o_us"):
        LIMITS.check(PulsePatternUs(1400, -1, 950, 550))
    with pytest.raises(UnsafePatternError, match="t_p_c_us"):
        LIMITS.check(PulsePatternUs(1400, 300, 5000, 550))
    with pytest.raises(UnsafePatternError, match="not a finite"):
        LIMITS.check(PulsePatternUs(math.nan, 300, 950, 550))


def test_too_short_a_window_has_no_box():
    with pytest.raises(ValueError, match="no safe brake window"):
        SafeLimits.from_window(250e-6, 3.5e-3)


# ------------------------------------------------------------ table

def test_base_pattern_is_relative_to_the_onset_and_learns():
    t = small_table()
    y = t.base_pattern(OP, "opening")
    assert y == pytest.approx([1.45e-3, 300e-6])                 # nominal onset 1.2 ms
    assert t.base_pattern(OP, "opening", onset_s=1.1e-3) == pytest.approx([1.35e-3, 300e-6])
    t.learn(OP, "opening", [1.38e-3, 320e-6], onset_s=1.1e-3, fraction=1.0)
    assert t.base_pattern(OP, "opening", 1.1e-3) == pytest.approx([1.38e-3, 320e-6], abs=1e-9)
    for _ in range(3):     # halfway, and it stays there when learnt again
        t.learn(OP, "opening", [1.39e-3, 340e-6], onset_s=1.1e-3, fraction=0.5)
    assert t.base_pattern(OP, "opening", 1.1e-3) == pytest.approx([1.37e-3, 320e-6], abs=1e-9)
    assert t.base_pattern(OP, "closing") == pytest.approx([0.98e-3, 550e-6])


def test_shipped_table_loads_and_is_finite():
    t = BaseTable.load(default_table_path())
    y = t.base_pattern(OP, "opening")
    assert np.all(np.isfinite(y)) and 1.0e-3 < y[0] < 2.0e-3
    assert 1.0e-3 < t.nominal_onset_s(OP, "opening") < 1.4e-3


# ------------------------------------------------------------ controller logic

def key_on_event(plant=None, temp_C: float = OP[2]):
    """The key-on diagnostic's record of ``plant`` (default: the nominal
    injector) through the real plant and acquisition."""
    plant = plant or default_injector()
    tr = key_on_traces([plant], [OperatingPoint(OP[0], OP[1], temp_C)])[0]
    return Acquisition(1, seed=3).sample_event(0, tr)


def test_first_event_fires_no_brake_or_the_table_then_the_table():
    braked = CylinderController(1, small_table(), LIMITS, OP)
    assert braked.key_on(key_on_event()) == pytest.approx(OP[2], abs=3.0)
    p0 = braked.next_pattern()
    # the table's brakes, early by the margin and shorter (the onset is predicted, not seen)
    cfg = ChannelConfig()
    m_o, m_c = (m / US for m in cfg.onset_margin_s)
    f_o, f_c = cfg.onset_width_factor
    assert (p0.t_p_o_us, p0.t_b_o_us) == pytest.approx((1450.0 - m_o, 300.0 * f_o), abs=0.1)
    assert (p0.t_p_c_us, p0.t_b_c_us) == pytest.approx((980.0 - m_c, 550.0 * f_c), abs=0.1)
    # without the key-on resistance (or with first_event_brake off): no brake
    off = CylinderController(1, small_table(), LIMITS, OP,
                             config=ChannelConfig(first_event_brake=False))
    off.key_on(key_on_event())
    assert off.next_pattern().t_b_o_us == 0.0
    c = CylinderController(1, small_table(), LIMITS, OP)
    p0 = c.next_pattern()
    assert p0.t_b_o_us == 0.0 and p0.t_b_c_us == 0.0
    c.tell_energies(5e-3, 1e-2)
    assert c.reinit_reason("opening") is ReinitReason.STARTUP
    p1 = c.next_pattern()
    assert (p1.t_p_o_us, p1.t_b_o_us) == pytest.approx((1450.0, 300.0))
    assert (p1.t_p_c_us, p1.t_b_c_us) == pytest.approx((980.0, 550.0))


def test_key_on_measures_a_scattered_coils_resistance():
    """The sense-stage record gives the coil's resistance as the Eq. 14
    equivalent temperature, off the sensor's by the resistance scatter."""
    rng = np.random.default_rng(7)
    for _ in range(3):
        plant = ScatterSpec().draw(default_injector(), rng)
        r_true = plant.coil.resistance_ohm(OP[2])
        t_eq = coil_temperature_C(r_true, 1.0, default_injector().coil)
        c = CylinderController(1, small_table(), LIMITS, OP)
        assert c.key_on(key_on_event(plant)) == pytest.approx(t_eq, abs=3.0)
        assert c.op_measured[2] == pytest.approx(t_eq, abs=3.0)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.floats(0.0, 0.5), st.just(math.nan), st.just(math.inf),
                          st.floats(1e-7, 1e-3)), min_size=20, max_size=60),
       st.integers(0, 2**16))
def test_patterns_never_leave_the_safe_limits(energies, seed):
    """Whatever the optimisers are told (noise, spikes, misfires), every
    pattern fired is inside the box."""
    rng = np.random.default_rng(seed)
    c = controller()
    for w in energies:
        p = c.next_pattern()
        assert inside(p)
        c.tell_energies(w, w * rng.uniform(0.1, 10.0) if math.isfinite(w) else w)
        if rng.uniform() < 0.05:
            c.reinit(ReinitReason.BENCH_REQUEST)


def test_modes_take_effect():
    c = controller()
    c.set_mode(ControlMode.OFF)
    p = c.next_pattern()
    assert p.t_b_o_us == 0.0 and p.t_b_c_us == 0.0
    assert c.state("opening") is OptimiserState.OFF
    c.set_mode(ControlMode.TABLE_ONLY)
    p = c.next_pattern()
    assert (p.t_p_o_us, p.t_b_o_us) == pytest.approx((1450.0, 300.0))
    assert c.state("closing") is OptimiserState.TABLE_ONLY
    c.set_mode(ControlMode.CLOSED_LOOP_2D)
    assert c.reinit_reason("opening") is ReinitReason.BENCH_REQUEST
    c.next_pattern()
    assert c.state("opening") in (OptimiserState.GRADIENT, OptimiserState.PRE_INIT)


def test_one_d_mode_holds_the_width():
    c = controller(ControlMode.CLOSED_LOOP_1D)
    widths, positions = set(), set()
    for _ in range(30):
        p = c.next_pattern()
        widths.add(round(p.t_b_o_us, 6))
        positions.add(round(p.t_p_o_us, 6))
        # a bowl 10 us wide: a 20 us error is well above the 15 % noise prior
        c.tell_energies(1e-4 * (1 + ((p.t_p_o_us - 1430.0) / 10.0) ** 2), 1e-4)
    assert len(widths) == 1 and len(positions) > 3
    assert c.state("opening") in (OptimiserState.ONE_D, OptimiserState.CONVERGED)


def test_manual_override_obeyed_and_rejected_outside_the_limits():
    c = controller()
    manual = PulsePatternUs(1500.0, 200.0, 900.0, 400.0)
    c.set_manual(manual)
    for _ in range(3):
        assert c.next_pattern() == manual
        c.tell_energies(1e-3, 1e-3)
    assert c.state("opening") is OptimiserState.MANUAL
    with pytest.raises(UnsafePatternError):
        c.set_manual(PulsePatternUs(1500.0, 5000.0, 900.0, 400.0))
    assert c.manual == manual                                 # the bad one changed nothing
    c.set_manual(None)
    assert c.manual is None and c.reinit_reason("closing") is ReinitReason.BENCH_REQUEST
    assert c.next_pattern() != manual


def test_frozen_controller_fires_the_table_and_does_not_learn():
    c = controller()
    c.freeze()
    before = c.table.relative.values.copy()
    for _ in range(5):
        p = c.next_pattern()
        assert (p.t_p_o_us, p.t_b_o_us) == pytest.approx((1450.0, 300.0))
        c.tell_energies(1e-5, 1e-5)
    np.testing.assert_array_equal(c.table.relative.values, before)
    assert c.state("opening") is OptimiserState.TABLE_ONLY
    c.unfreeze()
    assert c.reinit_reason("opening") is ReinitReason.FAULT


def test_converged_pattern_is_learnt_into_the_table():
    c = controller()
    y_star = np.array([1430.0, 280.0])
    fired = []
    for _ in range(120):
        p = c.next_pattern()
        z = (np.array([p.t_p_o_us, p.t_b_o_us]) - y_star) / [10.0, 25.0]
        w = 1e-5 + 1e-4 * float(z @ z)
        fired.append((w, p.t_p_o_us, p.t_b_o_us))
        c.tell_energies(w, 1e-4)
        if c.optimiser("opening").n_converged:
            break
    assert c.optimiser("opening").n_converged >= 1 and c.n_learned >= 1
    learnt = c.table.base_pattern(OP, "opening")
    assert abs(learnt[0] / US - 1430.0) < abs(1450.0 - 1430.0)
    # the base moved under the optimiser's offsets; the held pattern is still
    # the best pattern fired (the incumbent: the lowest within the noise
    # margin, noise_rel x accept_sigmas) moved by the hold offset, not
    # base_new + old offset
    cfg = c.config.dfp_open
    held = c.next_pattern()
    off_us = cfg.hold_offset[0] * cfg.scale_s[0] / US
    w_held = [w for w, tp, tb in fired
              if (tp + off_us, tb) == pytest.approx((held.t_p_o_us, held.t_b_o_us), abs=1e-6)]
    assert w_held and min(w_held) <= min(fired)[0] / (1.0 - cfg.noise_rel * cfg.accept_sigmas)


def test_expected_onset_follows_a_new_operating_point_from_its_first_event():
    """After a reinitialisation (an operating-point change) the expected onset
    is the first clean event's onset at once: the offsets learnt at the old
    point neither linger in the median nor count twice with the onset table."""
    c = controller()
    for _ in range(5):                                   # old point: lift-off 15 us late
        c._update_onset("opening", 1.215e-3, None)
    assert c.onset_s("opening") == pytest.approx(1.215e-3, abs=1e-9)
    c.reinit(ReinitReason.SUPPLY_VOLTAGE)
    assert c.onset_s("opening") == pytest.approx(1.215e-3, abs=1e-9)   # the best guess
    c._update_onset("opening", 1.195e-3, None)          # first event at the new point
    assert c.onset_s("opening") == pytest.approx(1.195e-3, abs=1e-9)
    c._update_onset("opening", 1.196e-3, None)
    assert 1.195e-3 <= c.onset_s("opening") <= 1.196e-3


def test_a_stop_whose_onset_is_never_seen_gets_one_event_without_its_brake():
    """A brake that keeps coming before the release (or catches the needle
    again) hides the onset that would correct it. After three such events
    the next one fires that stop without a brake; its energy is not told to
    the optimiser (it did not ask for that pattern); a clean onset ends it."""
    c = controller()
    p = c.next_pattern()
    assert p.t_b_c_us > 0
    c.tell_energies(1e-4, 1e-4)
    for _ in range(3):
        p = c.next_pattern()
        c._update_onset("closing", p.t_p_c_us * US + 400e-6, p.t_p_c_us * US)   # after the brake
        c.tell_energies(1e-4, 1e-4)
    probe = c.next_pattern()
    assert probe.t_b_c_us == 0 and probe.t_b_o_us > 0        # only the closing brake is dropped
    told = c.optimiser("closing").n_measurements
    told_open = c.optimiser("opening").n_measurements
    c._update_onset("closing", 0.8e-3, None)                 # the probe shows the release
    c.tell_energies(1e-4, 5e-3)
    assert c.optimiser("closing").n_measurements == told     # not the asked pattern
    assert c.optimiser("opening").n_measurements == told_open + 1
    assert c.next_pattern().t_b_c_us > 0                     # braking again
