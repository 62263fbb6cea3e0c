"""``simulate-measurement``: emulated bench recordings with an undeclared effect."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench_tool.identify.events import setup_event
from bench_tool.identify.measurement import read_measurement
from bench_tool.identify.pipeline import estimate_weights
from bench_tool.identify.synth import (P_RANGE_BAR, T_RANGE_C, U_RANGE_V, SynthConfig,
                                       simulate_measurement, truth_path)
from bench_tool.identify_cli import main


def test_cli_writes_file_and_truth_sidecar_without_naming_the_effect(tmp_path, capsys):
    out = tmp_path / "rec.csv"
    rc = main(["simulate-measurement", "--effect", "stop_adhesion", "--strength", "4", "--events",
               "8", "--seed", "3", "--out", str(out)])
    assert rc == 0
    text = out.read_text()
    assert "adhesion" not in text and "effect" not in text.lower() and "strength" not in text
    m = read_measurement(out)
    assert len(m) == 8 and all(e.has_lift for e in m)
    truth = json.loads(truth_path(out).read_text())
    assert truth["effect"] == "stop_adhesion" and truth["strength"] == 4.0
    assert truth["noise_current_A"] == 0.005 and truth["noise_lift_m"] == 1e-6
    assert len(truth["per_event"]) == 8


def test_same_seed_same_bytes_and_effect_none(tmp_path):
    cfg = SynthConfig(effect="none", events=3, seed=9)
    a, _ = simulate_measurement(cfg, tmp_path / "a.csv")
    b, side = simulate_measurement(cfg, tmp_path / "b.csv")
    assert a.read_bytes() == b.read_bytes()
    assert json.loads(side.read_text())["effect"] == "none"


def test_no_lift_gzip(tmp_path):
    out = tmp_path / "engine.csv.gz"
    assert main(["simulate-measurement", "--effect", "eddy_current", "--strength", "500",
                 "--events", "2", "--out", str(out), "--no-lift"]) == 0
    m = read_measurement(out)
    assert "lift_m" not in m.columns
    assert truth_path(out).name == "engine.truth.json"


def test_operating_points_spread_and_patterns_read_back_exactly(tmp_path):
    cfg = SynthConfig(effect="none", events=12, seed=4)
    path, side = simulate_measurement(cfg, tmp_path / "spread.csv")
    truth = json.loads(side.read_text())["per_event"]
    m = read_measurement(path)
    setups = [setup_event(e, "spread.csv") for e in m]
    for name, (lo, hi) in (("u_supply_V", U_RANGE_V), ("p_gas_bar", P_RANGE_BAR),
                           ("coil_temp_C", T_RANGE_C)):
        vals = [t[name] for t in truth]
        assert max(vals) - min(vals) > 0.7 * (hi - lo), name
    kinds = set()
    for s, t in zip(setups, truth):
        assert s.pattern.t_inj_s == pytest.approx(t["t_inj_s"], abs=1e-9)
        for got, want in ((s.pattern.brake_open, t["brake_open"]),
                          (s.pattern.brake_close, t["brake_close"])):
            assert (got is None) == (want is None)
            if got is not None:
                assert got.t_p_s == pytest.approx(want["t_p_s"], abs=1e-9)
                assert got.t_b_s == pytest.approx(want["t_b_s"], abs=1e-9)
        kinds.add((t["brake_open"] is not None, t["brake_close"] is not None))
        assert s.op.u_supply_V == t["u_supply_V"] and s.op.p_gas_bar == t["p_gas_bar"]
        assert s.sense_stage and s.switch_off
    assert len(kinds) == 4                 # none, opening, closing, both


def test_noise_levels_are_recovered_from_the_data(tmp_path):
    cfg = SynthConfig(effect="none", events=4, seed=2, noise_current_A=0.005, noise_lift_m=1e-6)
    path, _ = simulate_measurement(cfg, tmp_path / "noise.csv")
    w = estimate_weights([setup_event(e) for e in read_measurement(path)])
    assert w.sigma_i_A == pytest.approx(0.005, rel=0.15)
    assert w.sigma_x_m == pytest.approx(1e-6, rel=0.15)


@pytest.mark.parametrize("argv, needle", [
    (["--effect", "eddy_current", "--strength", "-1"], "must be >= 0"),
    (["--effect", "impact_law", "--strength", "1.5"], "strength"),
    (["--effect", "none", "--events", "0"], "must be >= 1"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, argv, needle):
    try:
        rc = main(["simulate-measurement", *argv, "--out", str(tmp_path / "x.csv")])
    except SystemExit as exc:      # argparse rejects it
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_missing_output_folder(tmp_path, capsys):
    rc = main(["simulate-measurement", "--effect", "none", "--out",
               str(tmp_path / "nope" / "x.csv")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "does not exist" in err and len(err.splitlines()) == 1


def test_noise_free_file_has_exact_model_values(tmp_path):
    cfg = SynthConfig(effect="none", events=1, seed=0, noise_current_A=0.0, noise_lift_m=0.0,
                      spread=0.0)
    path, _ = simulate_measurement(cfg, tmp_path / "clean.csv")
    ev = read_measurement(path).events[0]
    assert np.all(np.isfinite(ev.i_coil_A)) and ev.i_coil_A[0] == 0.0
    assert ev.lift_m.min() == 0.0 and ev.lift_m.max() > 2e-4
