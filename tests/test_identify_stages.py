"""The stages of the measured-data loop, each on its own (issue 10).

Data: our own plant through ``synth`` with an injector far from the default
one (300 turns, 0.15 mm stroke, 3 g, 40 V clamp, a 10 V / 250 ohm sense
stage), and the independent truth injector of ``tests/truth_injector``
(shares no code with the plant) for the magnetic description.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import truth_injector

from bench_tool.identify.basefit import PHYSICAL_LIMITS, on_bounds, widen
from bench_tool.identify.fit import weak_directions
from bench_tool.identify.initial import (flux_linkage, fit_static_magnetics, initialise,
                                         psi_points, static_current)
from bench_tool.identify.model import KNEE, make_space
from bench_tool.identify.pipeline import (IdentifyOptions, initialise_space,
                                          motion_only_parameters, poorly_identified, prepare,
                                          stop_reason_before_round, unexplained_reason)
from bench_tool.identify.synth import SynthConfig, simulate_measurement
from ecu_emulator.plant import (DrivePattern, OperatingPoint, default_injector, make_effect,
                                simulate_batch, simulate_batch_driven)

FOREIGN = {"coil.n_turns": 300.0, "mechanics.stroke_m": 0.15e-3, "mechanics.mass_kg": 3e-3,
           "power_stage.u_clamp_V": 40.0, "power_stage.u_sense_V": 10.0,
           "power_stage.r_sense_ohm": 250.0}


@pytest.fixture(scope="module")
def foreign_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("foreign") / "foreign.csv"
    simulate_measurement(SynthConfig(events=6, seed=3, spread=0.0), path, truth_changes=FOREIGN)
    return path


def test_voltage_driven_plant_follows_the_recorded_voltage():
    """Driven with the terminal voltage of a run with an unknown clamp and sense stage, the
    plant with the *default* power stage reproduces current and lift of that run."""
    truth = default_injector().with_changes(**FOREIGN)
    pat = DrivePattern(4.5e-3).with_brakes(1.0e-3, 0.15e-3, 0.5e-3, 0.2e-3)
    op = OperatingPoint()
    tr = simulate_batch(truth, [op], pat)[0]
    model = default_injector().with_changes(**{k: v for k, v in FOREIGN.items()
                                               if not k.startswith("power_stage")})
    u = tr.u_coil_V
    uv = np.where(np.abs(np.diff(u)) < 3.0, 0.5 * (u[:-1] + u[1:]), u[:-1])
    driven = simulate_batch_driven(model, [op], pat, [(tr.t_s[:-1], uv)])[0]
    assert np.sqrt(np.mean((driven.i_coil_A - tr.i_coil_A) ** 2)) < 2e-3
    assert np.max(np.abs(driven.lift_m - tr.lift_m)) < 2e-6
    # the pattern mode with the default power stage does not
    wrong = simulate_batch(model, [op], pat)[0]
    assert np.sqrt(np.mean((wrong.i_coil_A - tr.i_coil_A) ** 2)) > 0.05


def test_voltage_driven_entry_rejects_bad_voltage_records():
    op, pat = OperatingPoint(), DrivePattern(1e-3)
    with pytest.raises(ValueError, match="from t_s = 0"):
        simulate_batch_driven(default_injector(), [op], pat, [(np.array([1e-5, 2e-5]),
                                                               np.array([12.0, 12.0]))])
    with pytest.raises(ValueError, match="one .* pair per operating point"):
        simulate_batch_driven(default_injector(), [op], pat, [])


def test_sense_intervals_keep_the_driven_plant_exact_where_the_recorded_voltage_cannot():
    """With hysteresis the sense stage feeds the current back within a few microseconds;
    the 100 kHz recorded voltage cannot follow that, and the flux error it leaves persists
    (the pure recorded drive misses by tens of mA at the end of the record). With the sense
    intervals driven by the sense stage, the driven plant is the pattern plant again."""
    from bench_tool.identify.events import interval_voltage

    params = default_injector()
    effects = (make_effect("hysteresis", 43.0),)
    pat = DrivePattern(3.4e-3, t_record_after_off_s=3e-3)
    op = OperatingPoint()
    tr = simulate_batch(params, [op], pat, effects=effects)[0]
    drive = tr.drive.astype(int)
    ts, uv = interval_voltage(tr.t_s, tr.u_coil_V, tr.t_s[1:][np.diff(drive) != 0])
    sense = drive[:ts.size] == 2
    assert sense.any() and not sense.all()
    exact = simulate_batch_driven(params, [op], pat, [(ts, uv)], effects=effects,
                                  sense_intervals=[sense])[0]
    recorded = simulate_batch_driven(params, [op], pat, [(ts, uv)], effects=effects)[0]
    n = min(tr.i_coil_A.size, exact.i_coil_A.size, recorded.i_coil_A.size)
    assert np.max(np.abs(exact.i_coil_A[:n] - tr.i_coil_A[:n])) < 1e-6
    assert np.max(np.abs(recorded.i_coil_A[:n] - tr.i_coil_A[:n])) > 0.02
    with pytest.raises(ValueError, match="one entry per recorded interval"):
        simulate_batch_driven(params, [op], pat, [(ts, uv)], sense_intervals=[sense[:-1]])


@pytest.mark.parametrize("seed", [4, 7])
def test_off_stage_is_read_from_the_independent_truths_data(seed):
    """The truth injector's sense stage (a source behind a resistor, 2-12 V and 20-300 ohm,
    Zener-clamped) comes back from its noisy record (5 mA, 50 mV): the resistor within 2 %
    and the source within 4 % (over 20 noise draws of seed 7's first event: sd 0.4 % and 1 %),
    the clamp where the record shows it clearly (held 10 scatters above the stage's line), none
    where the truth never clamped; no stage is claimed without one."""
    from bench_tool.identify.events import setup_event

    for sense_stage in (True, False):
        inj = truth_injector.draw_injector(seed, sense_stage=sense_stage).injector
        specs = truth_injector.draw_events(inj, 3, seed)
        traces = truth_injector.simulate_events(inj, specs)
        m = truth_injector.to_measurement(inj, traces, seed, noise_u_V=0.05)
        setups = [setup_event(e, "truth") for e in m.events]
        if not sense_stage:
            assert all(s.off_stage is None for s in setups)
            continue
        ps = inj.power_stage
        for s, tr in zip(setups, traces, strict=True):
            st = s.off_stage
            assert st is not None
            assert st.u_sense_V == pytest.approx(ps.u_sense_V, rel=0.04)
            assert st.r_sense_ohm == pytest.approx(ps.r_sense_ohm, rel=0.02)
            # how far the clamp holds the voltage above the stage's line, in the fit's scatter
            off = (tr.drive != 1) & (tr.t_s >= 0)
            held = (tr.u_coil_V - (ps.u_sense_V - ps.r_sense_ohm * tr.i_A))[off]
            clear = held.max() / (ps.r_sense_ohm * truth_injector.files.NOISE_I_A)
            if clear > 10:
                assert st.u_clamp_V == pytest.approx(ps.u_clamp_V, abs=0.3)
            elif held.max() < 1e-9:
                assert st.u_clamp_V is None
            elif st.u_clamp_V is not None:          # barely clamped: either way, but right
                assert st.u_clamp_V == pytest.approx(ps.u_clamp_V, abs=0.3)
            assert s.off_intervals is not None and s.off_intervals.any()


def test_prepare_splits_events_and_estimates_the_noise(foreign_file):
    data = prepare([foreign_file], (), IdentifyOptions(), 20.0)
    assert len(data.train_setups) == 4 and len(data.val_setups) == 2
    assert data.use_lift
    assert data.weights.sigma_i_A == pytest.approx(0.005, rel=0.15)
    assert data.weights.sigma_x_m == pytest.approx(1e-6, rel=0.15)
    assert data.objective(make_space(), held_out=True).setups == data.val_setups


def test_flux_linkage_is_the_plants_flux_times_turns(foreign_file):
    data = prepare([foreign_file], (), IdentifyOptions(), 20.0)
    s = data.train_setups[0]
    truth = default_injector().with_changes(**FOREIGN)
    tr = simulate_batch(truth, [s.op], s.pattern)[0]
    psi = flux_linkage(s, truth.coil.resistance_ohm(s.op.coil_temp_C))
    ref = 300.0 * tr.flux_Wb[:psi.size]
    assert np.max(np.abs(psi - ref)) < 0.01 * np.max(ref)


def test_initialise_starts_from_the_data_not_the_default(foreign_file):
    """R20, stroke, turns and preload from the data; the boxes are wide enough for them."""
    data = prepare([foreign_file], (), IdentifyOptions(), 20.0)
    space, notes = initialise_space(data, IdentifyOptions())
    v = space.values
    assert v["coil.r20_ohm"] == pytest.approx(4.6, rel=0.01)
    assert v["mechanics.stroke_m"] == pytest.approx(0.15e-3, rel=0.02)
    assert v["coil.n_turns"] == pytest.approx(300.0, rel=0.05)
    assert v["mechanics.f_preload_N"] == pytest.approx(5.0, rel=0.25)
    for name in ("coil.n_turns", "mechanics.stroke_m", "mechanics.k_spring_N_per_m"):
        spec = space.specs[name]
        assert spec.lo < v[name] < spec.hi
    assert any("recorded coil voltage" in n for n in notes)
    assert any(n.startswith("magnetic description") for n in notes)
    # without --from-data the preset's start values stay
    plain, _ = initialise_space(data, IdentifyOptions(from_data=False))
    assert plain.values["mechanics.stroke_m"] == default_injector().mechanics.stroke_m


def test_static_fit_recovers_the_circuit_of_the_independent_truth():
    """The psi-i points of the truth injector (Froehlich-Kennelly steel, one iron path) are
    met to about the noise by the one-iron-path model with the knee parameter, and the
    knee comes out near 1 (the Froehlich-Kennelly law is the knee family at s = 1)."""
    from bench_tool.identify.events import setup_event
    from bench_tool.identify.pipeline import estimate_weights

    draw = truth_injector.draw_injector(2, sense_stage=False)
    inj = draw.injector
    specs = [dataclasses.replace(s, t_inj_s=round(s.t_inj_s * 1e5) / 1e5, t_b_open_s=0.0,
                                 t_b_close_s=0.0)
             for s in truth_injector.draw_events(inj, 4, 2)]
    m = truth_injector.to_measurement(inj, truth_injector.simulate_events(inj, specs), 2)
    setups = [setup_event(e, "truth") for e in m.events]
    w = estimate_weights(setups)
    masks = [np.ones(s.t_s.size, bool) for s in setups]
    mg = inj.magnetics
    pts = psi_points(setups, masks, inj.coil.r20_ohm, 20.0, inj.mechanics.stroke_m, w.sigma_x_m)
    space = make_space()
    space.use_single_iron(knee=True)
    space.base = space.base.with_changes(**{"mechanics.stroke_m": inj.mechanics.stroke_m})
    names = ["coil.n_turns", "magnetic.a_gap_m2", "magnetic.g_residual_m", "magnetic.core.mu_r",
             "magnetic.core.j_sat_T", "magnetic.a_core_m2", KNEE]
    # the truth, mapped onto the model (parasitic gap folded into the residual gap)
    mapped = dict(space.values) | {
        "coil.n_turns": mg.n_turns, "magnetic.a_gap_m2": mg.a_pole_m2,
        "magnetic.g_residual_m": mg.g_residual_m + mg.g_parasitic_m * mg.a_pole_m2 / mg.a_iron_m2,
        "magnetic.a_core_m2": mg.a_iron_m2, "magnetic.core.mu_r": mg.steel.mu_r_initial,
        "magnetic.core.j_sat_T": mg.steel.b_sat_T, KNEE: 1.0,
        "mechanics.stroke_m": inj.mechanics.stroke_m, "magnetic.l_core_m": mg.l_iron_m,
        "magnetic.l_casing_m": 1e-9, "magnetic.l_plunger_m": 1e-9}
    err = (static_current(space, mapped, pts) - pts.i_A) / w.sigma_i_A
    assert math.sqrt(np.mean(err ** 2)) < 3.0
    for name in ("coil.n_turns", "magnetic.a_gap_m2", "magnetic.a_core_m2"):
        spec = space.specs[name]
        space.specs[name] = dataclasses.replace(spec, lo=spec.lo / 10, hi=spec.hi * 10)
    space.values.update({k: mapped[k] for k in ("magnetic.l_core_m", "magnetic.l_casing_m",
                                                 "magnetic.l_plunger_m")})
    _, rms = fit_static_magnetics(space, pts, w.sigma_i_A, names)
    assert rms < 3.0


def test_on_bounds_and_widen():
    space = make_space()
    names = ("mechanics.mass_kg", "mechanics.k_res_upper", "coil.n_turns")
    lo, hi = space.bounds(names)
    f = SimpleNamespace(names=names, x=np.array([lo[0], hi[1], 0.5 * (lo[2] + hi[2])]))
    assert on_bounds(space, f) == {"mechanics.mass_kg": "lower", "mechanics.k_res_upper": "upper"}
    old = space.specs["mechanics.mass_kg"].lo
    assert widen(space, "mechanics.mass_kg", "lower", PHYSICAL_LIMITS)
    assert space.specs["mechanics.mass_kg"].lo == pytest.approx(old / 10)
    # restitution stops at its physical limit
    while widen(space, "mechanics.k_res_upper", "upper", PHYSICAL_LIMITS):
        pass
    assert space.specs["mechanics.k_res_upper"].hi == PHYSICAL_LIMITS["mechanics.k_res_upper"][1]


def _diag(current: float, lift: float | None, structured: bool = False):
    return SimpleNamespace(current_ratio=current, lift_ratio=lift, structured=structured)


def test_stop_reasons_before_a_round():
    opts = IdentifyOptions(max_effects=2)
    search = SimpleNamespace(round_no=1, added=[], partial=[],
                             current=SimpleNamespace(diagnosis=_diag(3.0, 2.0)))
    assert stop_reason_before_round(search, ["eddy_current"], opts) == ""
    search.current.diagnosis = _diag(1.0, 1.05)
    assert "nothing left to explain" in stop_reason_before_round(search, ["eddy_current"], opts)
    search.added = ["eddy_current"]
    assert stop_reason_before_round(search, ["eddy_current"], opts) == "every candidate is in the model"
    # a candidate judged partial at its best fit is not tried again
    search.added, search.partial = [], ["eddy_current"]
    assert "only part of the misfit" in stop_reason_before_round(search, ["eddy_current"], opts)
    search.added = ["eddy_current"]
    search.round_no = 3
    assert "limit of 2" in stop_reason_before_round(search, ["eddy_current", "hysteresis"], opts)


def test_unexplained_reason_and_poorly_identified():
    assert unexplained_reason(_diag(1.0, 1.0, False), []) == ""
    why = unexplained_reason(_diag(4.0, None, True), ["eddy_current"])
    assert "4x (current)" in why and "beyond eddy_current" in why
    space = make_space()
    fit = SimpleNamespace(se_rel={"mechanics.mass_kg": 0.5, "coil.r20_ohm": 0.001,
                                  "mechanics.k_res_upper": 20.0},
                          values=dict(space.values), names=("mechanics.mass_kg", "coil.r20_ohm",
                                                            "mechanics.k_res_upper"), se_data={})
    state = SimpleNamespace(space=space, fit=fit)
    poor = poorly_identified(state, use_lift=True, skip={})
    assert set(poor) == {"mechanics.mass_kg", "mechanics.k_res_upper"}
    # after consider(): the data's own standard errors judge, not the held parameters' share
    fit.se_data = {"mechanics.mass_kg": 0.01, "coil.r20_ohm": 0.001, "mechanics.k_res_upper": 20.0}
    assert set(poorly_identified(state, use_lift=True, skip={})) == {"mechanics.k_res_upper"}


def test_current_only_with_model_error_judges_with_the_held_share():
    """Current only: while the held-out current is at the noise, the data's own standard
    errors judge (our own plant: mass and preload fixed to 0.2 % though 420 % with the held
    parameters' share); once it is above :data:`NOISE_RATIO` x the noise (the model is not
    exact), the whole interval judges and the mechanics are named as seen only through it."""
    space = make_space()
    names = ("coil.n_turns", "coil.r20_ohm", "mechanics.mass_kg", "mechanics.f_preload_N")
    fit = SimpleNamespace(names=names, values=dict(space.values),
                          se_rel={"coil.n_turns": 0.4, "coil.r20_ohm": 0.01,
                                  "mechanics.mass_kg": 4.2, "mechanics.f_preload_N": 0.05},
                          se_data={"coil.n_turns": 0.001, "coil.r20_ohm": 0.001,
                                   "mechanics.mass_kg": 0.002, "mechanics.f_preload_N": 0.002})
    state = SimpleNamespace(space=space, fit=fit, diagnosis=_diag(0.94, None))
    assert poorly_identified(state, use_lift=False, skip={}) == {}
    assert motion_only_parameters(state, use_lift=False) == {}
    state.diagnosis = _diag(1.8, None, True)
    poor = poorly_identified(state, use_lift=False, skip={})
    assert set(poor) == {"coil.n_turns", "mechanics.mass_kg"}
    assert "held parameters' share" in poor["coil.n_turns"] and "1.8x" in poor["coil.n_turns"]
    motion = motion_only_parameters(state, use_lift=False)
    assert set(motion) == {"mechanics.mass_kg", "mechanics.f_preload_N"}
    assert "0.2 %" in motion["mechanics.f_preload_N"]
    # with lift the rule is the data's own errors, whatever the held-out current
    assert poorly_identified(state, use_lift=True, skip={}) == {}
    assert motion_only_parameters(state, use_lift=True) == {}


def test_current_only_with_one_iron_path_names_the_mechanics_even_at_the_noise():
    """One iron path leaves the magnetic circuit's scale free; without lift nothing fixes
    the motion's amplitude either (the benchmark's current-only #4: held-out current 1.10x
    the noise, stroke +126 %, mass -81 %, spring -80 %): the mechanics are named at the
    noise too, and with lift they are not."""
    space = make_space()
    space.use_single_iron(knee=True)
    names = ("coil.r20_ohm", "mechanics.mass_kg", "mechanics.k_spring_N_per_m")
    fit = SimpleNamespace(names=names, values=dict(space.values), se_rel={}, se_data={})
    state = SimpleNamespace(space=space, fit=fit, diagnosis=_diag(0.98, None))
    motion = motion_only_parameters(state, use_lift=False)
    assert set(motion) == {"mechanics.mass_kg", "mechanics.k_spring_N_per_m"}
    assert "one iron path" in motion["mechanics.mass_kg"]
    assert motion_only_parameters(state, use_lift=True) == {}
    space.iron = "paper"
    assert motion_only_parameters(state, use_lift=False) == {}


def test_initialise_uses_only_training_samples(foreign_file):
    """Masked-out samples (a time split's held-out third) do not enter the start values."""
    data = prepare([foreign_file], (), IdentifyOptions(), 20.0)
    space = make_space()
    masks = [np.zeros(s.t_s.size, bool) for s in data.train_setups]
    notes = initialise(space, data.train_setups, masks, data.weights.sigma_i_A,
                       data.weights.sigma_x_m)
    assert not any("lift plateau" in n for n in notes)
    assert space.values["mechanics.stroke_m"] == default_injector().mechanics.stroke_m


def test_weak_directions_name_the_combination_the_data_cannot_fix():
    rng = np.random.default_rng(0)
    a = rng.standard_normal(500)
    J = np.column_stack([a, a * (1 + 1e-9), 10 * rng.standard_normal(500)])
    weak = weak_directions(J, ["turns", "area", "stroke"])
    assert len(weak) == 1
    se, combo = weak[0]
    assert se > 1e3 and set(combo) == {"turns", "area"}
    assert weak_directions(J[:, 2:], ["stroke"]) == []
