"""Library effects on the independent truth (``tests/truth_injector``) where the effect's
own form reaches beyond what the loop allowed (issue 10: "every library effect at a
strength of 5-30 noise levels, on foreign injectors ... the held-out error where the
effect shows cut at least 3x").

- A lift-dependent gas force beyond 1 (the open seat's flow force pulls the needle
  toward the pole; the truth draws it up to 2): injector 102 of the benchmark's effect
  cases, 1.63 (25.7 noise levels). Its box was capped at 1; the fit ended on the cap, a
  second effect (flux leakage) was added to stand in for the rest, and the held-out lift
  stayed 11x the noise (cut 1.9x where it showed).
"""

from __future__ import annotations

import pytest

import truth_injector
from bench_tool.identify.pipeline import IdentifyOptions, identify

GAS = "lift_dependent_gas_force"


@pytest.mark.slow
def test_a_gas_force_that_reverses_at_full_lift_is_fitted_beyond_1(tmp_path):
    seed, knob = 102, 1.63
    inj = truth_injector.draw_injector(seed, sense_stage=False).injector.with_effect(GAS, knob)
    specs = [truth_injector.on_grid(s, 100e3) for s in truth_injector.draw_events(inj, 6, seed)]
    path = tmp_path / "gas.csv"
    truth_injector.write_case(path, inj, specs, seed,
                              traces=truth_injector.simulate_events(inj, specs))
    r = identify([path], options=IdentifyOptions(progress=False, candidates=(GAS,),
                                                 max_effects=1))
    d = r.to_dict()
    assert d["added_effects"] == [GAS]
    strength = d["effects"][0]["strength"]
    assert 1.3 < strength < 2.0, strength
    # the base model misses by far more (held-out lift 14x the noise on 12 events)
    assert r.before.diagnosis.lift_ratio > 5
    assert r.after.diagnosis.lift_ratio < 1.5
    assert r.after.diagnosis.current_ratio < 1.5


@pytest.mark.slow
def test_the_hysteron_width_is_chosen_for_the_injector(tmp_path):
    """Hysteresis on a foreign injector whose loop is wider in flux than the plant's default
    hysteron (injector 103: play 0.1 T on 35 mm^2 of iron, 3.5 uWb on 475 turns; the fit
    divides the flux linkage by about 340): with the width fixed at 2 uWb the held-out
    current stayed 1.5x the noise and the cut where it showed was 2.7x."""
    seed, knob = 103, 478.6
    inj = truth_injector.draw_injector(seed, sense_stage=True).injector.with_effect(
        "hysteresis", knob)
    specs = [truth_injector.on_grid(s, 100e3) for s in truth_injector.draw_events(inj, 6, seed)]
    path = tmp_path / "hyst.csv"
    truth_injector.write_case(path, inj, specs, seed,
                              traces=truth_injector.simulate_events(inj, specs))
    r = identify([path], options=IdentifyOptions(progress=False, candidates=("hysteresis",),
                                                 max_effects=1))
    d = r.to_dict()
    assert d["added_effects"] == ["hysteresis"]
    w = d["where_it_showed"]
    cut = w["current_excess_before"] / max(w["current_excess_after"], 1e-12)
    assert cut >= 3.0, (cut, w)
    assert r.after.diagnosis.current_ratio < 1.3
    assert d["effects"][0]["shape"]["width_Wb"] > 2e-6
