"""Physics of the plant: energy balance, steady state, force law, impacts,
the paper's qualitative behaviour, and robustness over the envelope."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ecu_emulator.plant import (DrivePattern, OperatingPoint, default_injector, make_effect,
                                simulate_batch, simulate_event)
from ecu_emulator.plant.materials import MU_0
from ecu_emulator.plant.temperature import coil_temperature_C

PARAMS = default_injector()


def field_energy_J(params, phi, x):
    """Stored magnetic energy W(Phi, x) = integral of Theta dPhi [J] (no leakage, no eddy)."""
    m = params.magnetic
    g = m.g_residual_m + params.mechanics.stroke_m - x
    w = phi ** 2 * g / (2 * MU_0 * m.a_gap_m2)
    for curve, l, a in ((m.core, m.l_core_m, m.a_core_m2), (m.casing, m.l_casing_m, m.a_casing_m2),
                        (m.plunger, m.l_plunger_m, m.a_plunger_m2)):
        w += l * a * curve.energy_density(phi / a)
    return w


@pytest.mark.parametrize("sense_stage", [True, False])
def test_energy_balance_over_an_event(sense_stage):
    """Electrical energy in = copper loss + magnetic energy change + mechanical
    work, and mechanical work = kinetic + spring/gas + damping + impact losses."""
    params = PARAMS.with_changes(**{"power_stage.sense_stage": sense_stage})
    pattern = DrivePattern().with_brakes(1.3e-3, 0.2e-3, 0.6e-3, 0.3e-3)
    tr = simulate_event(params, OperatingPoint(), pattern, sample_rate_hz=2e6)
    mech = params.mechanics
    t, u, i, phi, x, v = tr.t_s, tr.u_coil_V, tr.i_coil_A, tr.flux_Wb, tr.lift_m, tr.velocity_m_s
    e_in = np.trapezoid(u * i, t)
    copper = np.trapezoid(tr.resistance_ohm * i ** 2, t)
    d_field = field_energy_J(params, phi[-1], x[-1]) - field_energy_J(params, phi[0], x[0])
    f_mag = phi ** 2 / (2 * MU_0 * params.magnetic.a_gap_m2)
    work = np.trapezoid(f_mag * v, t)
    assert e_in > 0 and work > 0
    # electrical side
    assert abs(e_in - copper - d_field - work) < 0.005 * e_in
    # mechanical side
    f_hold = mech.f_preload_N + mech.k_gas_N_per_bar * tr.operating_point.p_gas_bar
    d_potential = 0.5 * mech.k_spring_N_per_m * (x[-1] ** 2 - x[0] ** 2) + f_hold * (x[-1] - x[0])
    d_kinetic = 0.5 * mech.mass_kg * (v[-1] ** 2 - v[0] ** 2)
    damping = np.trapezoid(mech.k_damping_Ns_per_m * v ** 2, t)
    impacts = sum(0.5 * mech.mass_kg * (im.v_before_m_s ** 2 - im.v_after_m_s ** 2) for im in tr.impacts)
    rest_losses = 0.5 * mech.mass_kg * sum(im.v_after_m_s ** 2 for im in tr.impacts
                                           if abs(im.v_after_m_s) < mech.v_stick_m_s)
    balance = work - d_kinetic - d_potential - damping - impacts - rest_losses
    assert impacts > 0
    assert abs(balance) < 0.01 * work


@pytest.mark.parametrize("u, temp", [(12.0, 58.7), (9.0, 20.0), (15.0, 120.0)])
def test_steady_state_current_is_u_over_r(u, temp):
    pattern = DrivePattern(t_inj_s=20e-3)
    tr = simulate_event(PARAMS, OperatingPoint(u, 9.3, temp), pattern)
    r = PARAMS.coil.resistance_ohm(temp)
    i_end_on = tr.i_coil_A[tr.t_s < pattern.t_inj_s][-1]
    assert i_end_on == pytest.approx(u / r, rel=2e-3)
    # and the Eq. 14 observer recovers the coil temperature from it
    assert coil_temperature_C(u, i_end_on, PARAMS.coil) == pytest.approx(temp, abs=1.0)


def test_resistance_at_fig5_point_is_5_3_ohm():
    assert PARAMS.coil.resistance_ohm(OperatingPoint().coil_temp_C) == pytest.approx(5.3, abs=0.01)


def test_force_matches_analytic_value_at_low_flux():
    """Unsaturated, with the needle on its seat: F = Phi^2 / (2 mu_0 A), and Phi
    follows N i / (R_gap + R_iron) with the initial permeabilities."""
    tr = simulate_event(PARAMS, OperatingPoint(12.0, 12.0, 20.0), DrivePattern(), sample_rate_hz=1e6)
    m = PARAMS.magnetic
    j = np.nonzero(tr.i_coil_A > 0.2)[0][0]           # early in the rise, still seated
    assert tr.lift_m[j] == 0.0
    r_gap = (m.g_residual_m + PARAMS.mechanics.stroke_m) / (MU_0 * m.a_gap_m2)
    r_iron = sum(l / (MU_0 * c.mu_r_initial() * a) for c, l, a in (
        (m.core, m.l_core_m, m.a_core_m2), (m.casing, m.l_casing_m, m.a_casing_m2),
        (m.plunger, m.l_plunger_m, m.a_plunger_m2)))
    phi_expected = PARAMS.coil.n_turns * tr.i_coil_A[j] / (r_gap + r_iron)
    assert tr.flux_Wb[j] == pytest.approx(phi_expected, rel=0.01)


def test_needle_leaves_its_seat_when_the_virtual_work_force_exceeds_the_hold_force():
    """The plant's magnetic force, seen through its motion: the needle lifts off
    when the force exceeds spring preload + gas force. The force at that moment
    comes from the magnetic circuit's stored energy, F = -dW/dx at constant flux
    (virtual work; a central difference of :func:`field_energy_J`), not from the
    force law under test."""
    op = OperatingPoint(12.0, 9.3, 20.0)
    tr = simulate_event(PARAMS, op, DrivePattern(), sample_rate_hz=2e6)
    mech = PARAMS.mechanics
    f_hold = mech.f_preload_N + mech.k_gas_N_per_bar * op.p_gas_bar

    def f_virtual_work(phi, dx=1e-9):
        return -(field_energy_J(PARAMS, phi, dx) - field_energy_J(PARAMS, phi, -dx)) / (2 * dx)

    k = np.nonzero(tr.lift_m > 0)[0][0]         # first sample off the seat
    # the flux rises monotonically up to the release: the force crossed f_hold in (k-1, k]
    before, at = f_virtual_work(tr.flux_Wb[k - 1]), f_virtual_work(tr.flux_Wb[k])
    step = at - before                           # force rise over one sample
    assert 0 < step < 0.01 * f_hold
    assert before - step <= f_hold <= at + step, (before, f_hold, at)


def test_restitution_law_at_every_impact():
    tr = simulate_event(PARAMS)
    assert len(tr.impacts) > 4
    for im in tr.impacts:
        k = PARAMS.mechanics.k_res_upper if im.stop == "pole" else PARAMS.mechanics.k_res_lower
        assert im.v_after_m_s == pytest.approx(-k * im.v_before_m_s, rel=1e-12)
        assert (im.v_before_m_s > 0) == (im.stop == "pole")


def test_needle_rests_at_stops_without_chattering():
    tr = simulate_event(PARAMS)
    hold = (tr.t_s > 3.0e-3) & (tr.t_s < tr.t_off_s)
    assert np.all(tr.lift_m[hold] == PARAMS.mechanics.stroke_m)
    assert np.all(tr.velocity_m_s[hold] == 0.0)
    end = tr.t_s > tr.t_s[-1] - 0.5e-3
    assert np.all(tr.lift_m[end] == 0.0)
    # a finite number of impacts: the bounce sequence ends
    assert tr.n_impacts_total < 40


def test_paper_behaviour_at_fig5_operating_point():
    """Opening within 1-2 ms, visible bouncing at both stops, and switch-off
    bouncing energy about twice the switch-on energy (section 4.1)."""
    tr = simulate_event(PARAMS, OperatingPoint(12.0, 9.3, 58.7))
    first_open = tr.first_impact("pole")
    assert 1.0e-3 < first_open.t_s < 2.0e-3
    assert len(tr.impacts_at("pole")) >= 3 and len(tr.impacts_at("seat")) >= 3
    rebound_height = first_open.v_after_m_s ** 2 / 2 / 1e4
    assert rebound_height > 1e-6
    ratio = tr.bouncing_energy("seat") / tr.bouncing_energy("pole")
    assert 1.5 < ratio < 3.0


def test_brake_pulses_can_land_the_needle_softly():
    """The landscape has soft landings (see scripts/landscape.py for the search)."""
    base = simulate_event(PARAMS)
    braked = simulate_event(PARAMS, pattern=DrivePattern().with_brakes(1.47e-3, 0.36e-3, 0.97e-3, 0.616e-3))
    assert braked.bouncing_energy("pole") < base.bouncing_energy("pole") / 10
    assert braked.bouncing_energy("seat") < base.bouncing_energy("seat") / 10
    assert abs(braked.first_impact("seat").v_before_m_s) < abs(base.first_impact("seat").v_before_m_s) / 10


def test_batch_equals_single_events():
    ops = [OperatingPoint(10.0, 8.0, 20.0), OperatingPoint(14.0, 11.0, 100.0), OperatingPoint()]
    pats = [DrivePattern(), DrivePattern().with_brakes(1.2e-3, 0.2e-3, 0.5e-3, 0.3e-3),
            DrivePattern(t_inj_s=3e-3)]
    batch = simulate_batch(PARAMS, ops, pats)
    for op, pat, tr in zip(ops, pats, batch):
        single = simulate_event(PARAMS, op, pat)
        assert np.array_equal(single.i_coil_A, tr.i_coil_A)
        assert np.array_equal(single.lift_m, tr.lift_m)
        assert single.impacts == tr.impacts


@settings(max_examples=40, deadline=None)
@given(u=st.floats(6.0, 16.0), p=st.floats(0.0, 12.0), temp=st.floats(-40.0, 140.0),
       t_p_o=st.floats(0.0, 2.5e-3), t_b_o=st.floats(0.0, 0.8e-3),
       t_p_c=st.floats(0.0, 1.5e-3), t_b_c=st.floats(0.0, 1.0e-3),
       effect=st.sampled_from([None, "eddy_current", "flux_leakage", "hysteresis", "stop_adhesion",
                               "lift_dependent_gas_force", "coil_resistance", "impact_law"]))
def test_no_nan_and_no_escape_over_the_envelope(u, p, temp, t_p_o, t_b_o, t_p_c, t_b_c, effect):
    from ecu_emulator.plant.effects import EFFECTS
    pattern = DrivePattern().with_brakes(t_p_o, t_b_o, t_p_c, t_b_c)
    effects = () if effect is None else (EFFECTS[effect](EFFECTS[effect].typical[1]),)
    tr = simulate_event(PARAMS, OperatingPoint(u, p, temp), pattern, effects)
    for arr in (tr.u_coil_V, tr.i_coil_A, tr.flux_Wb, tr.lift_m, tr.velocity_m_s):
        assert np.all(np.isfinite(arr))
    assert np.all(tr.lift_m >= 0.0) and np.all(tr.lift_m <= PARAMS.mechanics.stroke_m)
    assert np.all(tr.i_coil_A >= -1e-9)


EFFECT_SIGNATURES = {
    # effect: (strength, what it must change, compared with the paper's model)
    "eddy_current": lambda base, tr: tr.i_coil_A[30] > base.i_coil_A[30] * 1.02,
    "flux_leakage": lambda base, tr: tr.first_impact("pole").t_s > base.first_impact("pole").t_s + 20e-6,
    "hysteresis": lambda base, tr: np.max(np.abs(tr.i_coil_A - base.i_coil_A)) > 0.02,
    "stop_adhesion": lambda base, tr: tr.first_impact("seat").t_s > base.first_impact("seat").t_s + 20e-6,
    "lift_dependent_gas_force": lambda base, tr: tr.first_impact("pole").t_s < base.first_impact("pole").t_s - 5e-6,
    "coil_resistance": lambda base, tr: tr.i_coil_A[400] < base.i_coil_A[400] * 0.97,
    "impact_law": lambda base, tr: abs(tr.impacts[0].v_after_m_s) < abs(base.impacts[0].v_after_m_s) * 0.9,
}


@pytest.mark.parametrize("name", list(EFFECT_SIGNATURES))
def test_each_effect_changes_the_physics_it_models(name):
    from ecu_emulator.plant.effects import EFFECTS
    base = simulate_event(PARAMS)
    tr = simulate_event(PARAMS, effects=(make_effect(name, EFFECTS[name].typical[1]),))
    assert EFFECT_SIGNATURES[name](base, tr)
    off = simulate_event(PARAMS, effects=(make_effect(name, 0.0),))
    assert np.array_equal(off.i_coil_A, base.i_coil_A)


def test_switch_off_as_the_needle_leaves_the_seat_terminates():
    """Regression (found by the fitting loop): released by the static force but pushed
    back within the same step, the needle used to loop for ever at zero step length."""
    import dataclasses

    from ecu_emulator.plant import saturating_curve
    p = default_injector().with_changes(**{
        "coil.n_turns": 208.81658881968153, "coil.r20_ohm": 4.4868955311969465,
        "magnetic.g_residual_m": 3.7966195637078656e-05, "magnetic.a_gap_m2": 4.5016314186796795e-05,
        "mechanics.stroke_m": 0.00029287794823672187, "mechanics.mass_kg": 0.003675934932903323,
        "mechanics.k_spring_N_per_m": 1368.7766534140756, "mechanics.f_preload_N": 6.641990849648387,
        "mechanics.k_damping_Ns_per_m": 1.4604877663872966,
        "mechanics.k_gas_N_per_bar": 0.6869241536061294, "mechanics.k_res_upper": 0.6258543020188608,
        "mechanics.k_res_lower": 0.6359984604759248})
    core = saturating_curve("core", mu_r_initial=1035.6233798281175, j_sat_T=1.4192546278938019,
                            source="regression")
    p = dataclasses.replace(p, magnetic=dataclasses.replace(p.magnetic, core=core))
    tr = simulate_event(p, OperatingPoint(11.291, 6.211, 94.05),
                        DrivePattern(t_inj_s=0.00096, t_record_after_off_s=1e-5),
                        effects=(make_effect("lift_dependent_gas_force", 0.45666723183879016),))
    assert np.all(np.isfinite(tr.lift_m)) and tr.t_s[-1] > 0.96e-3


@pytest.mark.parametrize("pattern", [DrivePattern(), DrivePattern().with_brakes(1.2e-3, 0.2e-3, 0.5e-3, 0.3e-3),
                                     DrivePattern(t_inj_s=0.2e-3)], ids=["no-brake", "brakes", "short"])
def test_the_compiled_trace_summary_is_the_python_definition(pattern):
    """``Trace.summary`` (one compiled call per cylinder and cycle in the ECU)
    gives the energies of ``bouncing_energy``, the speed before the first
    impact of each phase (found here in ``Trace.impacts``, as does
    ``first_impact``) and the rebound as numpy computes it."""
    tr = simulate_event(PARAMS, OperatingPoint(), pattern)
    got = tr.summary()

    def first(stop):        # from all impacts, in time order
        t_min = 0.0 if stop == "pole" else tr.t_off_s
        return next((im for im in tr.impacts if im.stop == stop and im.t_s >= t_min), None)

    assert tr.first_impact("pole") == first("pole") and tr.first_impact("seat") == first("seat")

    def rebound(stop):
        im = first(stop)
        if im is None:
            return 0.0
        after = tr.t_s > im.t_s
        if stop == "pole":
            sel = after & (tr.t_s < tr.t_off_s)
            return float(np.max(tr.stroke_m - tr.lift_m[sel])) if sel.any() else 0.0
        return float(np.max(tr.lift_m[after])) if after.any() else 0.0

    def speed(stop):
        im = first(stop)
        return abs(im.v_before_m_s) if im is not None else 0.0

    assert got.w_pole == tr.bouncing_energy("pole") and got.w_seat == tr.bouncing_energy("seat")
    assert (got.v_impact_pole_m_s, got.v_impact_seat_m_s) == (speed("pole"), speed("seat"))
    assert (got.rebound_pole_m, got.rebound_seat_m) == (rebound("pole"), rebound("seat"))
