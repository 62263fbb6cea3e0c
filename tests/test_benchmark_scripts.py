"""The benchmark scripts run and write what their docstrings promise
(short runs: their numbers are not checked here, tests never assert times)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from scripts_module import load_script

REPO = Path(__file__).resolve().parents[1]


def test_bench_step_writes_its_table_and_json(tmp_path):
    out = tmp_path / "step.json"
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_step.py"), "--cycles", "3",
                          "--warmup", "1", "--repeats", "1", "--threads", "1", "--strategy", "nelder_mead",
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=REPO)
    assert run.returncode == 0, run.stderr
    assert "per cylinder-cycle" in run.stdout and "(nelder_mead)" in run.stdout
    res = json.loads(out.read_text())
    assert res["strategy"] == "nelder_mead" and "nelder_mead" in res["scenario"]
    assert res["n_cylinders"] == 4 and res["cycles"] == 3 and res["numba_threads"] == 1
    per_cycle = res["ms_per_cycle"]["median"]
    assert per_cycle > 0 and res["plant_ms_per_cycle"]["median"] < per_cycle
    assert abs(res["ms_per_cylinder_cycle"]["median"] * 4 - per_cycle) <= 1e-9 * per_cycle
    per = res["ms_per_cylinder_cycle"]
    assert len(per["repeat_medians"]) == 1 and per["median_of_repeats"] == per["repeat_medians"][0]
    assert res["meets_target"] is (per["median_of_repeats"] <= 0.6)


def test_bench_step_refuses_bad_counts():
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_step.py"), "--cycles", "0"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 2 and "must be >= 1" in run.stderr


def test_bench_identify_speed_mode_runs_the_loop_it_times(tmp_path):
    """scripts/bench_identify.py's default mode on 3 events (it had fallen behind the
    pipeline's stages once: an import of a removed function, found only by hand)."""
    bench = load_script("bench_identify")
    out = tmp_path / "speed.json"
    assert bench.main(["--events", "3", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["events"] == 3 and d["free_parameters"] >= 10 and d["fit_nfev"] >= 1
    assert d["fit_within_target"] is True
    assert d["identify_added_effects"][:1] == ["eddy_current"]   # the recording's effect
    # the loop's base fit from several starts is reported with its own times
    b = d["identify_base_fit"]
    assert b["starts_tried"] >= 3 and b["cpu_s"] > 0 and b["wall_s"] > 0


def test_bench_identify_effect_cases_are_distinct_and_keep_the_first_run(tmp_path):
    """--effect-cases K: K injectors and strengths per library effect; case 0 is the first
    benchmark's (seeds 100-104), chunks (--effect-first) give the same cases as one run."""
    bench = load_script("bench_identify")
    one = bench._foreign_cases(0, True, 0)
    three = bench._foreign_cases(0, True, 0, effect_cases=3)
    lib = [c for c in three if c["effect"] in bench.LIBRARY]
    assert [c["seed"] for c in one if c["effect"] in bench.LIBRARY] == list(range(100, 105))
    assert [c for c in one if c["effect"] in bench.LIBRARY] == lib[:5]
    assert len(lib) == 15 and len({c["seed"] for c in three}) == len(three)
    assert all(5.0 <= c["levels"] <= 30.0 for c in lib)
    assert sum(c["effect"] == "elastic_pole_stop" for c in three) == 1
    chunks = [c for k in range(3) for c in bench._foreign_cases(0, True, 0, effect_cases=1,
                                                               effect_first=k)]
    assert sorted(map(str, chunks)) == sorted(map(str, three))
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_identify.py"),
                          "--foreign", "0", "--effects", "--effect-cases", "-1"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 2 and "must be >= 0" in run.stderr


def test_bench_identify_judges_the_current_only_naming_against_the_truth():
    """The summary counts, over the current-only rows, the fitted shared parameters far off
    the truth (> 20 %) and right (<= 10 %) and how many of each the loop named; rows with
    lift do not count."""
    bench = load_script("bench_identify")
    base = {"effect": None, "added": [], "after_current": 1.0, "after_lift": None,
            "covered": {}, "stroke_err_pct": 0.0, "r20_err_pct": 0.0, "wall_s": 1.0,
            "cpu_s": 1.0, "interval_method": ""}
    rows = [base | {"lift": False, "not_identified": ["mechanics.mass_kg"],
                    "poorly_identified": ["coil.n_turns"],
                    "err_pct": {"mechanics.mass_kg": -77.0, "coil.n_turns": 5.0,
                                "mechanics.f_preload_N": -53.0, "coil.r20_ohm": 0.1,
                                "mechanics.k_gas_N_per_bar": 15.0}},
            base | {"lift": True, "not_identified": [], "poorly_identified": [],
                    "err_pct": {"mechanics.mass_kg": -50.0}}]
    s = bench._foreign_summary(rows, 1.0)
    assert s["current_only_far_off_named"] == [1, 2]
    assert s["current_only_right_named"] == [1, 2]
    assert any("> 20 % off the truth named 1/2, within 10 % named 1/2" in line
               for line in s["lines"])


def test_bench_observer_scatter_writes_its_summary(tmp_path):
    """``bench_observer.py --scatter 1`` (two cycles): the default-plant
    keys stay, and the scatter summary and the injector's numbers are in
    the JSON."""
    out = tmp_path / "obs.json"
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_observer.py"), "--seeds", "1",
                          "--scatter", "1", "--settle", "0", "--cycles", "2", "--out", str(out)],
                         capture_output=True, text=True, timeout=900, cwd=REPO)
    assert run.returncode == 0, run.stderr
    assert "summary over the scatter" in run.stdout
    res = json.loads(out.read_text())
    assert {"no brake", "braked (near optimum)", "scatter"} <= set(res)
    summary = res["scatter"]["summary"]
    assert summary["injectors"] == 1 and summary["cycles"] == 2
    stops = res["scatter"]["injectors"][0]["stops"]
    for stop in ("opening", "closing"):
        assert summary[stop]["median_ratio"] == stops[stop]["ratio"] > 0


def test_bench_observer_refuses_bad_counts():
    run = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_observer.py"), "--scatter", "-1"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 2 and "--scatter >= 0" in run.stderr
