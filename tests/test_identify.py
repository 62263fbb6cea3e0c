"""The measured-data loop on data with an undeclared effect (issue 6).

Data come from ``simulate-measurement``'s engine: the default injector with a
3 % manufacturing spread, one effect of the library at a seeded random
strength in the upper half of its typical range, 5 mA current noise and
1 um lift noise. The tool is not told the effect. To stay fast the tests use
6 events (4 fitted, 2 held out), short records, a compact free set
(8 parameters; the spread is on those the fit frees) and a smaller budget of
evaluations per fit than the CLI's.
"""

from __future__ import annotations

import json
import math
import re
import zlib
from dataclasses import replace

import numpy as np
import pytest

from bench_tool.identify.candidates import CandidateOptions
from bench_tool.identify.pipeline import IdentifyOptions, identify
from bench_tool.identify.synth import SynthConfig, knee_curve, simulate_measurement
from ecu_emulator.plant import EFFECTS, default_injector

FREE = ("coil.r20_ohm", "magnetic.core.mu_r", "magnetic.g_residual_m", "mechanics.mass_kg",
        "mechanics.f_preload_N", "mechanics.k_damping_Ns_per_m", "mechanics.k_res_upper",
        "mechanics.k_res_lower")
SPREAD = tuple(n for n in FREE if n != "magnetic.core.mu_r")
#: Effects that act mainly on the needle: judged on the lift RMS error.
NEEDLE_EFFECTS = {"stop_adhesion", "lift_dependent_gas_force", "impact_law"}
NOISE_I, NOISE_X = 0.005, 1e-6


def _config(effect: str, strength: float, seed: int, events: int = 6, lift: bool = True) -> SynthConfig:
    return SynthConfig(effect=effect, strength=strength, events=events, seed=seed, lift=lift,
                       noise_current_A=NOISE_I, noise_lift_m=NOISE_X, spread=0.03,
                       spread_parameters=SPREAD, t_inj_range_s=(3.0e-3, 3.8e-3),
                       t_record_after_off_s=3.0e-3)


def _strength(effect: str) -> float:
    """A seeded random strength in the upper half of the effect's typical range."""
    lo, hi = EFFECTS[effect].typical
    rng = np.random.default_rng(zlib.crc32(effect.encode()))
    return float(rng.uniform(0.5 * (lo + hi), hi))


def _identify(path, **kw):
    """The loop with a compact budget: 30 evaluations per fit, 10 per candidate fit."""
    return identify([path], options=IdentifyOptions(free=FREE, progress=False, max_iter=30,
                                                    candidate=CandidateOptions(max_iter=10), **kw))


def _channel_errors(result, effect: str) -> tuple[float, float, float]:
    """(before, after, noise-equivalent) held-out error in the channel where ``effect`` shows."""
    b, a = result.before.assessment, result.after.assessment
    if effect in NEEDLE_EFFECTS:
        return b.lift_rms_m, a.lift_rms_m, NOISE_X
    # NRMSE of pure noise: noise RMS over the held-out current's spread
    setups = result.setups_val
    spread = math.sqrt(np.mean(np.concatenate([s.i_A - np.mean(s.i_A) for s in setups]) ** 2))
    return b.current_nrmse, a.current_nrmse, NOISE_I / spread


@pytest.mark.parametrize("effect", list(EFFECTS))
def test_names_the_undeclared_effect_and_cuts_the_held_out_error(tmp_path, effect):
    strength = _strength(effect)
    path, truth = simulate_measurement(_config(effect, strength, seed=zlib.crc32(effect.encode()) % 1000),
                                       tmp_path / f"{effect}.csv")
    text = path.read_text()
    assert effect not in text and "effect" not in text.lower()      # not named in the file
    assert json.loads(truth.read_text())["effect"] == effect          # truth in the sidecar
    # Hysteresis behind the default injector's 20 ohm sense stage flips the coil's flux
    # within a few microseconds after switch-off: the 100 kHz recorded voltage misses that
    # feedback and the recorded drive alone leaves 1.4-5.4x the noise at the true
    # parameters (tests/test_identify_stages.py). The loop still names hysteresis first
    # with it and cuts the error 25x, but leaves 1.5x unexplained; with the sense stage
    # read from the data driving the off state, the model is exact again.
    r = _identify(path, drive="sense-stage" if effect == "hysteresis" else "recorded")
    before, after, floor = _channel_errors(r, effect)
    assert after <= before * 1.02                                     # never worse
    if before >= 3.5 * floor:
        # the effect shows: it must be named and the error cut at least three times
        assert r.added_effects and r.added_effects[0] == effect, (r.added_effects, before, after)
        assert before / after >= 3.0, (before, after)
        key = f"effect.{effect}"
        lo, hi = r.after.fit.ci95[key]
        assert lo <= r.after.fit.values[key] <= hi
        assert abs(r.after.fit.values[key] - strength) < 0.25 * strength
        assert not r.unexplained
    else:
        # Over the whole record the paper's model, its constants refitted, hides
        # the effect in the noise (impact_law: a restitution that falls with the
        # impact speed, refitted as one constant, leaves ~1.2x the noise over the
        # record, all of it in the bounces). Judge it where it shows: the phase
        # where the paper's model misses most, the same samples before and after.
        w = r.where_it_showed
        ch = "lift" if effect in NEEDLE_EFFECTS else "current"
        noise = w.noise_lift_m if ch == "lift" else w.noise_current_A
        excess_before, excess_after = w.excess(ch, "before"), w.excess(ch, "after")
        if excess_before >= 2.0 * noise:
            assert r.added_effects == [effect], (r.added_effects, w)
            assert excess_after <= excess_before / 3.0, w          # error above the noise cut 3x
            assert abs(r.after.fit.values[f"effect.{effect}"] - strength) < 0.25 * strength
        else:
            # too weak to matter even there: whatever was added must be right or nothing
            assert all(e == effect for e in r.added_effects), r.added_effects
        if effect == "impact_law":
            assert w.phase == "impact_bounce" and excess_before >= 2.0 * noise, \
                "the test should exercise the case where it shows in its phase"
    if effect != "impact_law":
        assert before >= 3.5 * floor, "the test should exercise the visible case"


def test_no_missing_effect_adds_nothing(tmp_path):
    path, _ = simulate_measurement(_config("none", 0.0, seed=21), tmp_path / "none.csv")
    r = _identify(path)
    assert r.added_effects == []
    assert not r.unexplained
    d = r.to_dict()
    assert d["before"]["current_nrmse"] == d["after"]["current_nrmse"]
    # the residual of the paper's model is at the noise level and white
    assert r.before.diagnosis.current_ratio < 1.15 and r.before.diagnosis.lift_ratio < 1.15
    assert r.before.diagnosis.white


@pytest.mark.parametrize("case", ["plunger_knee", "sense_voltage"])
def test_effect_outside_the_library_is_not_claimed(tmp_path, case):
    """A plant change no candidate models: a sharper B-H knee of the plunger (the
    fit's B-H parametrisation cannot take that shape), or a sense stage at 3 V
    where the ECU's power stage is specified with 2 V (a value the fit holds)."""
    kw = ({"truth_curves": {"plunger": knee_curve("plunger", 1200.0, 1.45, 6.0, "sharp knee")}}
          if case == "plunger_knee" else {"truth_changes": {"power_stage.u_sense_V": 3.0}})
    path, _ = simulate_measurement(_config("none", 0.0, seed=11), tmp_path / f"{case}.csv", **kw)
    # the sense stage is outside the model only where the model drives its own power stage
    # (driven with the recorded coil voltage, the power stage plays no part: next test)
    r = _identify(path, drive="pattern") if case == "sense_voltage" else _identify(path)
    assert r.unexplained                      # clear structure is left, and said so
    assert r.unexplained_reason
    if r.added_effects:
        # only what truly improves the held-out error, and the claim is on held-out data
        assert r.after.val_residual.sse < 0.95 * r.before.val_residual.sse
        accepted = [c for c in r.candidates if c.accepted and c.name in r.added_effects]
        assert all(c.val_gain >= 0.05 and c.noise_p < 0.01 for c in accepted)
    else:
        assert r.after.val_residual.sse == r.before.val_residual.sse


def test_recorded_coil_voltage_leaves_no_residual_from_an_unknown_sense_stage(tmp_path):
    """The same 3 V sense stage, with the model driven by the recorded coil voltage (the
    default, as the paper's observer): nothing is left to explain and nothing is added."""
    path, _ = simulate_measurement(_config("none", 0.0, seed=11), tmp_path / "sense.csv",
                                   truth_changes={"power_stage.u_sense_V": 3.0})
    r = _identify(path)
    assert r.added_effects == []
    assert not r.unexplained
    assert r.before.diagnosis.current_ratio < 1.2 and r.before.diagnosis.lift_ratio < 1.2
    # the stage read from the data (for --drive sense-stage) is the truth's, said in the notes
    said = [re.search(r"sense stage: ([0-9.]+) V through ([0-9.]+) ohm", n) for n in r.notes]
    u_sense, r_sense = next(map(float, m.groups()) for m in said if m)
    assert u_sense == pytest.approx(3.0, rel=0.04)
    assert r_sense == pytest.approx(default_injector().power_stage.r_sense_ohm, rel=0.02)


def test_current_only_data_is_fitted_and_the_effect_found(tmp_path):
    """Without the lift trace the loop still fits, finds the missing series resistance and
    cuts the held-out error; it says that it judged on the current only. (With the recorded
    coil voltage driving the model, the back-EMF carries the needle's motion: at 5 mA every
    free parameter may be identified here; the next test is the one about naming.)"""
    path, _ = simulate_measurement(_config("coil_resistance", 1.0, seed=5, lift=False),
                                   tmp_path / "nolift.csv")
    r = _identify(path)
    d = r.to_dict()
    assert d["after"]["lift_rms_m"] is None and d["before"]["lift_rms_m"] is None
    assert d["after"]["opening_time_error_s"] is None
    assert r.added_effects == ["coil_resistance"]
    assert d["after"]["current_nrmse"] < d["before"]["current_nrmse"] / 3
    assert any("current only" in n for n in d["notes"])


def test_current_only_data_names_what_it_cannot_identify(tmp_path):
    """Current only, at 15 mA: the damping's noise-only standard error is 14-20 % (seeds 5,
    6), three times the 5 % limit, so it must be named; the resistance, the magnetic circuit,
    the mass and the preload stay below 1 % and must be fitted, not named."""
    cfg = replace(_config("none", 0.0, seed=5, lift=False), noise_current_A=3 * NOISE_I)
    path, _ = simulate_measurement(cfg, tmp_path / "nolift15mA.csv")
    r = identify([path], options=IdentifyOptions(free=FREE, progress=False, max_iter=30,
                                                 max_effects=0))
    d = r.to_dict()
    named = set(d["not_identified"]) | set(d["poorly_identified"])
    assert "mechanics.k_damping_Ns_per_m" in named, named
    well_fixed = {"coil.r20_ohm", "magnetic.core.mu_r", "magnetic.g_residual_m",
                  "mechanics.mass_kg", "mechanics.f_preload_N"}
    assert not named & well_fixed, named
    assert well_fixed <= set(r.after.fit.names)
    assert any("current only" in n for n in d["notes"])


def test_single_record_without_switch_off_uses_a_time_split(tmp_path):
    """A pull-in record: one event, supply never switched off."""
    from bench_tool.identify.measurement import MeasuredEvent, write_measurement
    from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_event

    tr = simulate_event(default_injector(), OperatingPoint(12.0, 0.0, 20.0),
                        DrivePattern(t_inj_s=6e-3, t_record_after_off_s=1e-5))
    keep = tr.t_s < 6e-3
    rng = np.random.default_rng(3)
    ev = MeasuredEvent(event=0, time_s=tr.t_s[keep], u_coil_V=tr.u_coil_V[keep],
                       i_coil_A=tr.i_coil_A[keep] + 0.005 * rng.standard_normal(keep.sum()),
                       lift_m=tr.lift_m[keep] + 1e-6 * rng.standard_normal(keep.sum()),
                       drive=tr.drive[keep])
    path = write_measurement(tmp_path / "pullin.csv", [ev])
    r = identify([path], options=IdentifyOptions(free=("coil.r20_ohm", "mechanics.mass_kg"),
                                                 progress=False, max_effects=0))
    d = r.to_dict()
    assert d["validation"]["mode"] == "time-split"
    assert any("no switch-off" in n for n in d["notes"])
    assert any("gas pressure not recorded" in n for n in d["notes"])
    assert d["after"]["closing_time_error_s"] is None
    # the held-out third is the hold phase: little variance, so judge the RMS error
    assert d["after"]["current_rms_A"] < 3 * 0.005
    assert d["after_train"]["fit_pct"] > 95
