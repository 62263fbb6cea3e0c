"""The base fit of the paper's model from several starts (issue 10, "several starts").

Data: effect-free injector #0 of ``scripts/bench_identify.py --foreign`` (the
independent truth of ``tests/truth_injector``), 12 events, 5 mA / 1 um.

- The same injector's events with and without the benchmark's second rounding
  to the sample grid fit to the same SSE level. Before, they did not (SSE/n
  72 against 1.0): the rounding left edges one ulp after their sample, the
  sample then showed the old drive state, and the recorded coil voltage the
  model is driven with put the edge a whole sample (10 us of a 70 V step)
  late. No start of the fit can undo that: the data differed, not the minimum.
- A base fit far above the noise (such a one-sample-late edge, made on
  purpose) is retried from more starts and says so, in the notes and in the
  JSON's ``base_fit``, instead of being handed on as if it fitted.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import truth_injector
from bench_tool.identify.basefit import (FAR_SSE_PER_SAMPLE, LHS_BOX_SHARE, LHS_HALF_WIDTH,
                                         LHS_STARTS, RETRY_STARTS, _half_width, lhs_starts)
from bench_tool.identify.fit import Progress
from bench_tool.identify.model import make_space
from bench_tool.identify.pipeline import (IdentifyOptions, fit_paper_model, identify,
                                          initialise_space, prepare)
from scripts_module import load_script

OPTIONS = IdentifyOptions(progress=False, candidates=())


def _bench():
    return load_script("bench_identify")


@pytest.fixture(scope="module")
def injector0():
    inj = truth_injector.draw_injector(0, sense_stage=False).injector
    return inj, truth_injector.draw_events(inj, 12, 0)


def _base_fit(tmp_path: Path, name: str, inj, specs):
    path = tmp_path / f"{name}.csv"
    truth_injector.write_case(path, inj, specs, 0,
                              traces=truth_injector.simulate_events(inj, specs))
    data = prepare([path], [], OPTIONS, 20.0)
    space, _ = initialise_space(data, OPTIONS)
    with Progress(False) as progress:
        return fit_paper_model(space, data, OPTIONS, progress)


def _sse_n(base) -> float:
    return base.state.fit.sse_per_sample


def test_events_rounded_once_more_fit_to_the_same_level(tmp_path, injector0):
    inj, specs = injector0
    once = _base_fit(tmp_path, "once", inj, specs)
    twice = _base_fit(tmp_path, "twice", inj, [_bench()._on_grid(s) for s in specs])
    assert _sse_n(once) < 1.5 and _sse_n(twice) < 1.5, (_sse_n(once), _sse_n(twice))
    assert abs(_sse_n(once) - _sse_n(twice)) < 0.05
    # the starts are reported: the data's, the mechanics stage's, the hypercube's
    starts = twice.starts
    assert starts["starts_tried"] >= 2 + LHS_STARTS and not starts["retried"]
    assert not starts["far_from_noise"]
    labels = [s["start"] for s in starts["starts"]]
    assert "the start values" in labels and "hypercube 1" in labels
    assert (starts["short_sse_per_sample_min"] <= starts["short_sse_per_sample_median"]
            <= starts["short_sse_per_sample_max"])
    assert starts["sse_per_sample"] <= starts["short_sse_per_sample_min"] + 1e-9


def test_a_base_fit_far_above_the_noise_is_retried_and_says_so(tmp_path, injector0):
    inj, specs = injector0
    # every main pulse ends one ulp after its sample: the recorded voltage puts the
    # switch-off a sample late, which no parameter of the model can follow
    late = [dataclasses.replace(s, t_inj_s=float(np.nextafter(s.t_inj_s, np.inf))) for s in specs]
    base = _base_fit(tmp_path, "late", inj, late)
    starts = base.starts
    assert starts["retried"]
    first = [s for s in starts["starts"] if not s["start"].startswith("retry")]
    assert min(s["short_sse_per_sample"] for s in first) > FAR_SSE_PER_SAMPLE
    assert sum(s["start"].startswith("retry") for s in starts["starts"]) == RETRY_STARTS
    assert any("retried from" in n for n in base.notes)
    if starts["far_from_noise"]:
        assert any("far above the noise level" in n and "effects added" in n for n in base.notes)


def test_hypercube_starts_stay_in_the_box_and_repeat():
    space = make_space("injector")
    names = list(space.free)
    a = lhs_starts(space, names, space.values, 5, 1.0, "h")
    b = lhs_starts(space, names, space.values, 5, 1.0, "h")
    assert list(a) == [f"h {k}" for k in range(1, 6)] and a == b
    lo, hi = space.bounds(names)
    z0 = space.z_of(names)
    hw = np.array([_half_width(space.specs[n]) for n in names])
    # log parameters by group; a linear one (restitution: natural unit 0.1) spans a share
    # of its box, not +-0.04
    for n, w in zip(names, hw, strict=True):
        spec = space.specs[n]
        if spec.log:
            assert w == LHS_HALF_WIDTH[spec.group]
        else:
            lo_z, hi_z = spec.z_bounds()
            assert w == pytest.approx(LHS_BOX_SHARE * (hi_z - lo_z) / 2)
    assert _half_width(space.specs["mechanics.k_res_upper"]) * 0.1 > 0.15
    zs = np.array([space.z_of(names, v) for v in a.values()])
    assert np.all(zs >= lo - 1e-12) and np.all(zs <= hi + 1e-12)
    assert np.all(np.abs(zs - z0) <= hw + 1e-12)
    # a Latin hypercube: each parameter's five values fall in five different strata
    # of its (unclipped) range
    inside = np.all((z0 - hw > lo) & (z0 + hw < hi))
    if inside:
        strata = np.floor((zs - (z0 - hw)) / (2 * hw / 5)).astype(int)
        assert all(len(set(col)) == 5 for col in strata.T)


@pytest.fixture(scope="module")
def current_only0(tmp_path_factory, injector0):
    """Injector #0's current-only copy (the benchmark's "current only #0") through the loop,
    candidates off (the paper's model alone): (its JSON, the truth injector)."""
    inj, specs = injector0
    specs = [truth_injector.on_grid(s, 100e3) for s in specs]
    path = tmp_path_factory.mktemp("current_only") / "current_only.csv"
    truth_injector.write_case(path, inj, specs, 0,
                              traces=truth_injector.simulate_events(inj, specs), with_lift=False)
    r = identify([path], options=dataclasses.replace(OPTIONS, max_effects=0))
    return r.to_dict(), inj


def test_current_only_names_the_stroke_it_cannot_fix(current_only0):
    """Without lift the stroke has no measurement of its own, and its standard errors (0.3 %
    from the data, 6 % with the held parameters) said it was fixed while the fit put it twice
    the truth. The report must name it as not identified from current-only data; the
    resistance, which the settled u/i measures, must not be named."""
    d, inj = current_only0
    assert d["after"]["lift_rms_m"] is None
    assert "mechanics.stroke_m" in d["not_identified"], (d["not_identified"],
                                                         d["poorly_identified"])
    assert "current only" in d["not_identified"]["mechanics.stroke_m"]
    named = set(d["not_identified"]) | set(d["poorly_identified"])
    assert "coil.r20_ohm" not in named
    assert d["parameters"]["coil.r20_ohm"]["value"] == pytest.approx(inj.coil.r20_ohm, rel=0.02)


def test_current_only_names_every_parameter_far_off_the_truth(current_only0):
    """The same fit. With the paper's three materials its held-out current was 8x the noise
    and the parameters the current sees only through that model were off (turns -42 %,
    spring +76 %, mass -21 %) with data-alone standard errors as small as 0.08 %. The base
    fit with one iron path (chosen on the held-out events) comes near the noise, but its
    turns and areas scale out together: the turns ended 112 % off at a 2.9 % standard
    error. Every shared parameter more than 20 % off the truth must be named, the turns
    with that scale, the mechanics as seen only through the motion of a model that is not
    exact; the resistance stays unnamed (above)."""
    d, inj = current_only0
    assert 1.1 * d["noise"]["current_A"] < d["after"]["current_rms_A"] < 2 * d["noise"]["current_A"]
    assert any("chosen: single" in n for n in d["notes"]), d["notes"]
    named = {**d["poorly_identified"], **d["not_identified"]}
    bench = _bench()
    far = {}
    for name, (group, attr) in bench.SHARED.items():
        row = d["parameters"].get(name)
        if row and row["free"]:
            err = row["value"] / getattr(getattr(inj, group), attr) - 1
            if abs(err) > 0.2:
                far[name] = err
    assert "coil.n_turns" in far, far
    missed = {n: e for n, e in far.items() if n not in named}
    assert not missed, (missed, named)
    assert "scale out together" in named["coil.n_turns"]
    assert d["parameters"]["coil.n_turns"].get("ci95") is None
    for name in ("mechanics.mass_kg", "mechanics.f_preload_N"):
        assert name in d["not_identified"] and "through the motion" in d["not_identified"][name]


def test_the_magnetic_description_is_chosen_on_the_held_out_events(tmp_path):
    """Injector 223 (the benchmark's hysteresis #2 without its hysteresis; Froehlich-Kennelly
    steel on one iron path). Its static psi-i points, a few hundred samples at the two stops,
    chose the paper's three arctan materials, whose base fit left held-out current and lift
    1.49x / 1.15x the noise (SSE/n 1.38 in training); with one iron path and the knee the
    same base fit reaches 1.15x / 1.04x (1.04). The base fit must be run with each
    description and the held-out events must choose."""
    seed = 223
    inj = truth_injector.draw_injector(seed, sense_stage=True).injector
    specs = [truth_injector.on_grid(s, 100e3) for s in truth_injector.draw_events(inj, 12, seed)]
    path = tmp_path / "twin223.csv"
    truth_injector.write_case(path, inj, specs, seed,
                              traces=truth_injector.simulate_events(inj, specs))
    data = prepare([path], [], OPTIONS, 20.0)
    space, _ = initialise_space(data, OPTIONS)
    assert space.magnetic_variant == "paper"
    assert set(space.magnetic_descriptions) == {"paper", "single", "single-knee"}
    with Progress(False) as progress:
        base = fit_paper_model(space, data, OPTIONS, progress)
    sse = base.starts["held_out_sse_per_sample_by_description"]
    assert set(sse) == {"paper", "single", "single-knee"}
    chosen = base.state.space.magnetic_variant
    assert chosen != "paper" and sse[chosen] == min(sse.values())
    assert sse[chosen] < 0.8 * sse["paper"], sse
    assert base.state.diagnosis.current_ratio < 1.3
    assert any(f"chosen: {chosen}" in n for n in base.notes)
