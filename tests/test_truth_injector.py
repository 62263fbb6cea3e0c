"""Sanity of the independent truth injector (tests/truth_injector).

The loop's acceptance rests on this simulator, so its physics is checked here
against laws, not against the project's plant: the energy balance of an
event, the steady current u/R, the needle inside its stops, the impact law,
the work-energy theorem up to the first impact, and that random draws of the
family open and close.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench_tool.identify.measurement import read_measurement
from truth_injector import (EFFECT_KNOBS, EventSpec, TruthInjector, draw_events, draw_injector, effect_size,
                            event_model, knob_for_noise_levels, read_truth, simulate, simulate_events, write_case)
from truth_injector.model import b_of_h, h_of_b

PACKAGE = Path(__file__).parent / "truth_injector"


@pytest.fixture(scope="module")
def drawn() -> TruthInjector:
    return draw_injector(seed=11).injector


def test_shares_no_code_with_the_plant():
    for path in PACKAGE.glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] == "ecu_emulator" for n in names), f"{path.name} imports {names}"
    # Nor indirectly: importing the package (with the file-format writer) loads no plant module.
    code = "import sys, truth_injector; print(any(m.startswith('ecu_emulator') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parent, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("b", [-2.5, -1.2, -1e-3, 0.0, 1e-6, 0.3, 1.0, 1.6, 1.9, 2.4, 3.5])
def test_bh_inverse_is_exact(b):
    steel = TruthInjector().magnetics.steel
    assert b_of_h(steel, h_of_b(steel, b)) == pytest.approx(b, rel=1e-10, abs=1e-14)


@pytest.mark.parametrize("effects", [{}, {"eddy_current": 200.0}, {"flux_leakage": 0.3}])
def test_energy_balance_of_one_event(drawn, effects):
    """Electrical input = copper loss + eddy loss + stored magnetic energy + magnetic work."""
    inj = drawn
    for name, value in effects.items():
        inj = inj.with_effect(name, value)
    spec = EventSpec(t_inj_s=3.5e-3, temp_C=60.0, u_supply_V=12.5, p_gas_bar=8.0)
    tr = simulate(inj, spec)
    model = event_model(inj, spec)
    e = tr.energy_J
    picks = np.linspace(0, tr.t_s.size - 1, 25).astype(int)
    scale = float(np.max(np.abs(e["in"])))
    assert scale > 1e-3  # a real event, not an empty one
    for j in picks:
        stored = model.stored_energy(tr.phi_Wb[j], tr.x_m[j])
        residual = e["in"][j] - e["copper"][j] - e["eddy"][j] - e["mech"][j] - stored
        assert abs(residual) < 2e-4 * scale, (tr.t_s[j], residual, scale)
    if effects.get("eddy_current"):
        assert e["eddy"][-1] > 1e-3 * scale


def test_steady_state_current_is_u_over_r(drawn):
    spec = EventSpec(t_inj_s=25e-3, t_after_s=1e-3, temp_C=75.0, u_supply_V=13.0)
    tr = simulate(drawn, spec)
    on = np.flatnonzero(tr.t_s < spec.t_inj_s)[-1]
    r = drawn.coil.resistance_ohm(75.0)
    assert r == pytest.approx(drawn.coil.r20_ohm * (1 + 3.93e-3 * 55.0))
    assert tr.i_A[on] == pytest.approx(tr.u_coil_V[on] / r, rel=1e-4)
    assert tr.u_coil_V[on] == pytest.approx(13.0 - drawn.power_stage.r_switch_ohm * tr.i_A[on], rel=1e-9)


def _fine_times(t0: float, t1: float, n: int = 4000) -> np.ndarray:
    return np.linspace(t0, t1, n)


def test_impacts_follow_the_restitution_law(drawn):
    spec = EventSpec(t_inj_s=3.5e-3)
    tr = simulate(drawn, spec)
    assert tr.impacts, "the event must have impacts"
    m = drawn.mechanics
    for im in tr.impacts[:6]:
        e = m.e_pole if im.stop == "pole" else m.e_seat
        dt = 2e-8
        probe = simulate(drawn, spec, t_sample_s=im.t_s + dt * np.array([-2.0, -1.0, 1.0, 2.0]))
        v = probe.v_m_s
        # Extrapolated to the impact instant from both sides (the needle accelerates meanwhile).
        v_before, v_after = 2 * v[1] - v[0], 2 * v[2] - v[3]
        assert v_before == pytest.approx(im.v_before_m_s, rel=1e-3, abs=1e-4)
        if im.v_after_m_s == 0.0:  # came to rest
            assert abs(im.v_before_m_s) * e < m.v_rest_m_s
            assert v_after == 0.0
        else:
            assert v_after / v_before == pytest.approx(-e, rel=2e-3)
        # Toward the stop before, away from it (or at rest) after.
        toward = 1.0 if im.stop == "pole" else -1.0
        assert toward * v_before > 0 and toward * v_after <= 0


def test_first_impact_velocity_obeys_work_energy(drawn):
    """1/2 m v^2 at the pole = magnetic work - spring, preload and gas work - damping loss."""
    spec = EventSpec(t_inj_s=3.5e-3, p_gas_bar=7.0)
    tr = simulate(drawn, spec)
    t_leave, t_hit = tr.t_leave_seat_s, tr.t_open_s
    assert t_leave is not None and t_hit is not None and t_hit > t_leave
    fine = simulate(drawn, spec, t_sample_s=np.concatenate(([t_leave], _fine_times(t_leave, t_hit)[1:-1], [t_hit])))
    m, s = drawn.mechanics, drawn.mechanics.stroke_m
    w_mag = fine.energy_J["mech"][-1] - fine.energy_J["mech"][0]
    w_spring = m.preload_N * s + 0.5 * m.k_spring_N_per_m * s * s
    w_gas = m.k_gas_N_per_bar * spec.p_gas_bar * s
    w_damp = m.damping_Ns_per_m * np.trapezoid(fine.v_m_s ** 2, fine.t_s)
    v_hit = tr.impacts[0].v_before_m_s
    assert 0.5 * m.mass_kg * v_hit ** 2 == pytest.approx(w_mag - w_spring - w_gas - w_damp, rel=2e-3)


@pytest.mark.parametrize("seed", range(20))
def test_random_draws_open_close_and_stay_inside_the_stops(seed):
    draw = draw_injector(seed)
    inj = draw.injector
    stroke = inj.mechanics.stroke_m
    assert 0.1e-3 <= stroke <= 0.5e-3 and 100 <= inj.magnetics.n_turns <= 500
    assert 2e-3 <= inj.mechanics.mass_kg <= 8e-3 and 2e3 <= inj.mechanics.k_spring_N_per_m <= 20e3
    assert 2.0 <= inj.mechanics.preload_N <= 10.0 and 2.0 <= inj.coil.r20_ohm <= 8.0
    assert 30.0 <= inj.power_stage.u_clamp_V <= 60.0
    spec = EventSpec(t_inj_s=draw.t_open_worst_s + 1e-3, t_after_s=4e-3, u_supply_V=12.0, temp_C=50.0,
                     p_gas_bar=8.0)
    tr = simulate(inj, spec)
    assert tr.opened and tr.t_open_s < spec.t_inj_s
    assert tr.closed and tr.t_closed_s < spec.t_end_s
    assert np.all(tr.x_m >= 0.0) and np.all(tr.x_m <= stroke * (1 + 1e-12))
    after_close = [im.stop for im in tr.impacts if im.t_s >= tr.t_closed_s]
    assert set(after_close) == {"seat"}  # closed means closed: no return to the pole
    assert tr.x_m[-1] < 0.05 * stroke


def test_events_of_a_draw_all_open_and_close(drawn):
    specs = draw_events(drawn, n_events=12, seed=5)
    assert len(specs) == 12
    assert sum(s.t_b_open_s > 0 for s in specs) == 6
    for tr in simulate_events(drawn, specs):
        assert tr.opened and tr.closed and tr.t_open_s < tr.spec.t_inj_s


@pytest.mark.parametrize("seed", [1, 4, 5])
def test_every_drive_edge_is_exactly_on_a_sample_in_the_new_state(seed):
    """The bench's driver and recorder share a clock: the sample at an edge shows the new
    state. Edges computed as sums (brake start + width) used to land one ulp after their
    sample on 1-4 of 36 edges of these seeds, which the reader then put a sample late."""
    inj = draw_injector(seed, sense_stage=bool(seed % 2)).injector
    specs = draw_events(inj, n_events=12, seed=seed)
    for spec, tr in zip(specs, simulate_events(inj, specs), strict=True):
        for t_edge, state in spec.edges(inj.power_stage.sense_stage)[1:]:
            k = round(t_edge * 100e3)
            assert t_edge == k / 100e3 == tr.t_s[k], (spec, t_edge)
            assert tr.drive[k] == state and tr.drive[k - 1] != state, (spec, t_edge)


def test_same_seed_same_injector_other_seed_other():
    assert draw_injector(4).injector == draw_injector(4).injector
    assert draw_injector(4).injector != draw_injector(5).injector


@pytest.mark.parametrize("name,value", [("eddy_current", 300.0), ("stop_adhesion", 3.0),
                                        ("lift_dependent_gas_force", 0.3), ("hysteresis", 300.0),
                                        ("flux_leakage", 0.3), ("elastic_pole_stop", 2e6)])
def test_every_effect_changes_the_signals(drawn, name, value):
    specs = [EventSpec(t_inj_s=3.5e-3, u_supply_V=12.0, temp_C=40.0, p_gas_bar=8.0)]
    size = effect_size(drawn, specs, name, value)
    assert max(size.values()) > 1.0
    assert drawn.with_effect(name, value).effects.active() == (name,)


def test_elastic_pole_stop_lets_the_needle_into_the_pole(drawn):
    tr = simulate(drawn.with_effect("elastic_pole_stop", 2e6), EventSpec())
    stroke = drawn.mechanics.stroke_m
    assert tr.x_m.max() > stroke * 1.001 and tr.opened and tr.closed


def test_adhesion_delays_the_closing(drawn):
    spec = EventSpec()
    base = simulate(drawn, spec)
    held = simulate(drawn.with_effect("stop_adhesion", 3.0), spec)
    assert held.t_closed_s > base.t_closed_s


def test_knob_for_noise_levels_hits_the_target(drawn):
    specs = [EventSpec(t_inj_s=3.0e-3)]
    knob = knob_for_noise_levels(drawn, specs, "eddy_current", 10.0, signal="current", rel_tol=0.05)
    size = effect_size(drawn, specs, "eddy_current", knob)
    assert size["current"] == pytest.approx(10.0, rel=0.05)


def test_files_and_truth_round_trip(tmp_path, drawn):
    specs = draw_events(drawn, n_events=3, seed=1)
    traces = simulate_events(drawn, specs)
    full, truth = write_case(tmp_path / "a.csv", drawn, specs, seed=2, traces=traces)
    bare, _ = write_case(tmp_path / "b.csv.gz", drawn, specs, seed=2, traces=traces, with_lift=False,
                         with_u_coil=False)
    m_full, m_bare = read_measurement(full), read_measurement(bare)
    assert len(m_full) == 3 and m_full.metadata["u_coil_recorded"] == "true"
    assert "lift_m" in m_full.columns and "lift_m" not in m_bare.columns
    assert m_bare.metadata["u_coil_recorded"] == "false"
    ev, tr = m_full.events[0], traces[0]
    assert np.std(ev.i_coil_A - tr.i_A) == pytest.approx(5e-3, rel=0.1)
    assert np.std(ev.lift_m - tr.x_m) == pytest.approx(1e-6, rel=0.1)
    np.testing.assert_array_equal(ev.u_coil_V, tr.u_coil_V)
    # The commanded voltage: supply while connected, 0 otherwise (the clamp is not seen).
    bare_u = m_bare.events[0].u_coil_V
    assert set(np.unique(bare_u)) == {0.0, specs[0].u_supply_V}
    inj_back, record = read_truth(full)
    assert inj_back == drawn and truth.exists()
    assert record["summary"]["stroke_m"] == drawn.mechanics.stroke_m
    assert [e["t_open_s"] for e in record["per_event"]] == [t.t_open_s for t in traces]


def test_invalid_parameters_name_the_field():
    with pytest.raises(ValueError, match="mechanics.stroke_m"):
        dataclasses.replace(TruthInjector().mechanics, stroke_m=-1.0)
    with pytest.raises(ValueError, match="unknown effect"):
        TruthInjector().with_effect("magic", 1.0)
    assert set(EFFECT_KNOBS) >= {"eddy_current", "stop_adhesion", "hysteresis", "elastic_pole_stop"}
    assert math.isfinite(TruthInjector().coil.resistance_ohm(20.0))


def test_hysteresis_dissipates_and_more_with_a_wider_loop(drawn):
    """Over a whole event (flux back near zero) the energy not accounted for is the hysteresis loss: >= 0."""
    spec = EventSpec(t_inj_s=3.0e-3, t_after_s=6e-3)
    losses = []
    for h_c in (0.0, 200.0, 800.0):
        inj = drawn.with_effect("hysteresis", h_c)
        tr = simulate(inj, spec)
        model = event_model(inj, spec)
        e = tr.energy_J
        stored = model.stored_energy(tr.phi_Wb[-1], tr.x_m[-1])
        losses.append(e["in"][-1] - e["copper"][-1] - e["eddy"][-1] - e["mech"][-1] - stored)
    scale = float(np.max(np.abs(simulate(drawn, spec).energy_J["in"])))
    assert abs(losses[0]) < 1e-4 * scale
    assert 0.0 < losses[1] < losses[2]


def test_power_stage_clamp_and_sense_current():
    inj = draw_injector(seed=2, sense_stage=True).injector
    ps = inj.power_stage
    spec = EventSpec(t_inj_s=3.0e-3, t_after_s=6e-3, temp_C=35.0)
    tr = simulate(inj, spec)
    assert np.all(np.abs(tr.u_coil_V) <= ps.u_clamp_V * (1 + 1e-12))
    off = tr.t_s >= spec.t_inj_s
    assert tr.u_coil_V[off].min() == pytest.approx(-ps.u_clamp_V)  # the clamp takes the current down
    # Long after closing, the sense stage drives u_sense through r_sense and the coil.
    i_sense = ps.u_sense_V / (ps.r_sense_ohm + inj.coil.resistance_ohm(35.0))
    assert tr.i_A[-1] == pytest.approx(i_sense, rel=1e-3)
    assert set(np.unique(tr.drive)) == {1, 2}
    plain = simulate(draw_injector(seed=2, sense_stage=False).injector, spec)
    assert set(np.unique(plain.drive)) == {0, 1} and abs(plain.i_A[-1]) < 1e-4


def test_command_line_writes_a_case(tmp_path):
    from truth_injector.__main__ import main

    out = tmp_path / "case.csv"
    assert main(["--out", str(out), "--seed", "3", "--events", "2", "--effect", "stop_adhesion", "--knob", "2.0",
                 "--no-lift"]) == 0
    m = read_measurement(out)
    assert len(m) == 2 and "lift_m" not in m.columns
    inj, record = read_truth(out)
    assert record["effects"] == {"stop_adhesion": 2.0} and inj.effects.adhesion_N == 2.0
