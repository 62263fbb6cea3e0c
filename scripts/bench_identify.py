#!/usr/bin/env python3
"""Benchmark of the measured-data loop (issue 6): a fit of 12 events at 100 kHz.

Emulates 12 bench events (default injector with a 3 % spread, an undeclared
eddy-current effect of 800 A/(Wb/s), 5 mA / 1 um noise, 8 ms records at
100 kHz), then times

1. ``fit``: the least-squares fit of the paper's model (14 free parameters,
   B-H and mechanics among them) to all 12 events (the issue's target:
   <= 60 s on this 2-core machine); the loop's own base fit from several
   starts is timed inside step 2 (``identify_base_fit``);
2. ``identify``: the whole loop on the same file (8 events fitted, 4 held
   out; baseline fit, residual diagnosis, all 7 candidates, refits,
   assessment).

The simulator's JIT is warmed up first (numba caches it on disk anyway).

``--sweep`` instead runs the whole loop with the CLI's defaults on 12-event
recordings of every effect of the library (strength drawn, seeded, in the
upper half of its typical range), of no effect, and of two plant changes
outside the library (a sharper plunger B-H knee; a 3 V sense stage where the
ECU is specified with 2 V), and prints before/after held-out errors.

``--closed-loop EFFECT STRENGTH`` closes the loop of issue 6 step 5:
emulated recording with that effect -> identify -> base-value tables from
the uncorrected (paper's) and the corrected model (``--lut``; the quick
2 x 2 x 2 calibration grid unless ``--full-grid``) -> the emulated ECU on
the plant that produced the data, once with each table, at three operating
points: true bouncing energy of the first cycle after the (power-up)
reinitialisation and cycles until within 10 % of the achievable reduction.

``--foreign N`` runs the loop on N random injectors of the independent truth
family (``tests/truth_injector``: its own solve_ivp model, Froehlich-Kennelly
B-H, its own driver; nothing shared with the plant the loop fits): 12 events
each, 5 mA / 1 um noise, every second injector with the sense stage, drive
edges on the 100 kHz acquisition grid, each exactly at its sample (the FPGA
switches synchronously, as the measurement format's reader assumes). Cases: effect-free (N); with
``--effects``, each library effect at a drawn strength of 5-30 noise levels
on its own injector (``--effect-cases K``: K injectors and strengths per
effect), and the elastic pole stop (outside the library) at 10;
current-only copies of the first ``--current-only`` injectors. The table
gives held-out current / lift RMS in noise levels before and after, stroke
and R20 errors, the effects added, interval coverage of the parameters both
models share, and the wall time per case.

Usage: ``scripts/bench_identify.py [--out FILE.json] [--events N] [--sweep]
[--closed-loop EFFECT STRENGTH [--full-grid]] [--foreign N [--effects]
[--current-only K] [--effect-cases K] [--effect-first K0]]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 60.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the timings as JSON")
    ap.add_argument("--events", type=int, default=12, help="events (default 12)")
    ap.add_argument("--sweep", action="store_true", help="every effect through the whole loop")
    ap.add_argument("--closed-loop", nargs=2, metavar=("EFFECT", "STRENGTH"),
                    help="tables from the uncorrected and corrected model on the truth plant")
    ap.add_argument("--full-grid", action="store_true", help="calibrate on the shipped grid")
    ap.add_argument("--foreign", type=int, metavar="N",
                    help="the loop on N injectors of the independent truth family")
    ap.add_argument("--effects", action="store_true",
                    help="with --foreign: every library effect and one outside it")
    ap.add_argument("--current-only", type=int, default=1, metavar="K",
                    help="with --foreign: current-only copies of the first K injectors (default 1)")
    ap.add_argument("--first", type=int, default=0, metavar="SEED",
                    help="with --foreign: the first injector's seed (default 0; for a run in "
                         "chunks: --foreign 10 --first 10)")
    ap.add_argument("--effect-cases", type=int, default=1, metavar="K",
                    help="with --effects: K cases (injector and strength) per library effect "
                         "(default 1)")
    ap.add_argument("--effect-first", type=int, default=0, metavar="K0",
                    help="with --effects: the first case index per effect (default 0; the "
                         "elastic pole stop runs only with 0; for a run in chunks)")
    ap.add_argument("--summarise", type=Path, nargs="+", metavar="JSON",
                    help="the summary of the rows of earlier --foreign runs (chunks) together")
    ns = ap.parse_args(argv)
    if ns.events < 3:
        print("bench_identify: --events must be >= 3", file=sys.stderr)
        return 2
    from bench_tool.identify.evaluate import Watchdog
    if ns.summarise:
        return summarise(ns.summarise, ns.out)
    if ns.foreign is not None:
        if ns.foreign < 0 or ns.effect_cases < 0 or ns.effect_first < 0:
            print("bench_identify: --foreign, --effect-cases and --effect-first must be >= 0",
                  file=sys.stderr)
            return 2
        with Watchdog():
            return foreign(ns.foreign, ns.events, ns.effects, ns.current_only, ns.out, ns.first,
                           ns.effect_cases, ns.effect_first)
    if ns.sweep:
        with Watchdog():
            return sweep(ns.events, ns.out)
    if ns.closed_loop:
        with Watchdog():
            return closed_loop(ns.closed_loop[0], float(ns.closed_loop[1]), ns.events, ns.out,
                               quick=not ns.full_grid)

    from bench_tool.identify.fit import Objective, Progress, fit
    from bench_tool.identify.pipeline import IdentifyOptions, identify, initialise_space, prepare
    from bench_tool.identify.synth import SynthConfig, simulate_measurement
    from ecu_emulator.plant import default_injector, simulate_event

    simulate_event(default_injector())            # JIT warm-up
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.csv"
        cfg = SynthConfig(effect="eddy_current", strength=800.0, events=ns.events, seed=1)
        simulate_measurement(cfg, path)
        # the loop's own start (from the data), then one fit of every event
        data = prepare([path], [], IdentifyOptions(), 20.0)
        space, _ = initialise_space(data, IdentifyOptions())
        setups = data.train_setups + data.val_setups
        n_samples = sum(s.t_s.size for s in setups)
        obj = Objective(space, setups, data.weights)
        show = sys.stderr.isatty()
        t0 = time.perf_counter()
        with Progress(show) as progress:
            res = fit(obj, space.free, max_iter=40, progress=progress,
                      label=f"fit of {ns.events} events")
        t_fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = identify([path], options=IdentifyOptions(progress=show))
        t_identify = time.perf_counter() - t0
    out = {
        "events": ns.events, "samples": n_samples, "sample_rate_hz": 100e3,
        "free_parameters": len(res.names), "cpu_count": os.cpu_count(),
        "fit_s": round(t_fit, 2), "fit_nfev": res.nfev, "fit_njev": res.njev,
        "fit_sse_per_sample": res.sse_per_sample,
        "identify_s": round(t_identify, 2), "identify_added_effects": result.added_effects,
        "target_s": TARGET_S, "fit_within_target": t_fit <= TARGET_S,
        # the loop's own base fit (several starts, on its training events)
        "identify_base_fit": {k: result.base_fit.get(k) for k in (
            "starts_tried", "retried", "sse_per_sample", "wall_s", "cpu_s",
            "wall_s_all_descriptions", "cpu_s_all_descriptions",
            "held_out_sse_per_sample_by_description")},
    }
    print(f"fit of {ns.events} events ({n_samples} samples at 100 kHz, {len(res.names)} free "
          f"parameters): {t_fit:.1f} s ({res.nfev} evaluations, {res.njev} Jacobians) — target "
          f"<= {TARGET_S:.0f} s: {'met' if t_fit <= TARGET_S else 'MISSED'}")
    b = out["identify_base_fit"]
    print(f"whole identify loop on the same file: {t_identify:.1f} s, added "
          f"{', '.join(result.added_effects) or 'nothing'}; its base fit from "
          f"{b['starts_tried']} starts: {b['wall_s']} s ({b['cpu_s']} s CPU), SSE/n "
          f"{b['sse_per_sample']:.3g}")
    if b["wall_s_all_descriptions"] is not None:
        print("  with every magnetic description fitted (held-out SSE/n "
              + ", ".join(f"{v} {e:.3g}" for v, e in b["held_out_sse_per_sample_by_description"].items())
              + f"): base stage {b['wall_s_all_descriptions']:.1f} s "
              f"({b['cpu_s_all_descriptions']:.1f} s CPU)")
    if ns.out:
        ns.out.parent.mkdir(parents=True, exist_ok=True)
        ns.out.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return 0 if t_fit <= TARGET_S else 1


def closed_loop(effect: str, strength: float, events: int, out_path: Path | None,
                quick: bool = True) -> int:
    """Issue 6 step 5 on an emulated recording (see the module docstring)."""
    from bench_tool.identify.lut import calibrate_table, closed_loop_check, summarise_check
    from bench_tool.identify.pipeline import IdentifyOptions, identify
    from bench_tool.identify.synth import SynthConfig, simulate_measurement, truth_from_sidecar
    from ecu_emulator.plant import OperatingPoint

    with tempfile.TemporaryDirectory() as tmp:
        path, side = simulate_measurement(SynthConfig(effect=effect, strength=strength,
                                                      events=events, seed=5), Path(tmp) / "rec.csv")
        truth, truth_effects = truth_from_sidecar(side)
        t0 = time.perf_counter()
        r = identify([path], options=IdentifyOptions(progress=sys.stderr.isatty()))
        print(f"identify: added {', '.join(r.added_effects) or 'nothing'} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        tables = {}
        for name, state in (("uncorrected", r.before), ("corrected", r.after)):
            t0 = time.perf_counter()
            params, effects = state.space.build(state.fit.values)
            table = calibrate_table(params, effects, quick=quick)
            p = Path(tmp) / f"lut_{name}.json"
            table.save(p)
            tables[name] = p
            print(f"table from the {name} model: {time.perf_counter() - t0:.0f} s", flush=True)
        ops = [OperatingPoint(12.0, 8.0, 40.0), OperatingPoint(14.0, 10.0, 80.0),
               OperatingPoint(11.5, 7.0, 60.0)]
        check = closed_loop_check(truth, truth_effects, tables, ops, cycles=30)
    summary = summarise_check(check)
    for op, per_stop in check.items():
        for stop, per_table in per_stop.items():
            print(f"{op:26s} {stop:8s} " + "  ".join(
                f"{name}: W1 {v['first_cycle_w']:.2e}, converged after "
                f"{v['cycles_to_converge'] if v['cycles_to_converge'] is not None else '>30'}"
                for name, v in per_table.items()))
    for name, s in summary.items():
        print(f"{name:12s} mean first-cycle W {s['mean_first_cycle_w']:.3e}, mean cycles to "
              f"converge {s['mean_cycles_to_converge']:.1f}")
    if out_path:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps({"effect": effect, "strength": strength,
                                        "added_effects": r.added_effects, "quick_grid": quick,
                                        "summary": summary, "check": check}, indent=2) + "\n",
                            encoding="utf-8")
    return 0


def sweep(events: int, out_path: Path | None) -> int:
    """Every effect, no effect and two out-of-library changes through ``identify``."""
    import zlib

    import numpy as np

    from bench_tool.identify.pipeline import IdentifyOptions, identify
    from bench_tool.identify.synth import SynthConfig, knee_curve, simulate_measurement
    from ecu_emulator.plant import EFFECTS

    cases = [(name, name, {}) for name in EFFECTS] + [("none", "none", {})] + [
        ("outside: plunger B-H knee", "none",
         {"truth_curves": {"plunger": knee_curve("plunger", 1200.0, 1.45, 6.0, "sharp knee")}}),
        ("outside: sense stage 3 V", "none", {"truth_changes": {"power_stage.u_sense_V": 3.0}}),
    ]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, effect, kw in cases:
            if effect in EFFECTS:
                lo, hi = EFFECTS[effect].typical
                rng = np.random.default_rng(zlib.crc32(effect.encode()))
                strength = float(rng.uniform(0.5 * (lo + hi), hi))
            else:
                strength = 0.0
            seed = zlib.crc32(label.encode()) % 1000
            path = Path(tmp) / f"{seed}.csv"
            simulate_measurement(SynthConfig(effect=effect, strength=strength, events=events,
                                             seed=seed), path, **kw)
            t0 = time.perf_counter()
            r = identify([path], options=IdentifyOptions(progress=False))
            d = r.to_dict()
            row = {"case": label, "truth_effect": effect, "truth_strength": strength,
                   "added_effects": d["added_effects"],
                   "estimates": {e["name"]: [e["strength"], e["ci95"]] for e in d["effects"]},
                   "unexplained": d["unexplained"], "wall_s": round(time.perf_counter() - t0, 1)}
            for k in ("before", "after"):
                row[k] = {m: d[k][m] for m in ("current_nrmse", "fit_pct", "current_rms_A",
                                                "lift_rms_m", "opening_time_error_s",
                                                "closing_time_error_s", "bouncing_energy_error")}
            rows.append(row)
            b, a = row["before"], row["after"]
            print(f"{label:28s} s={strength:8.4g} added={','.join(row['added_effects']) or '-':28s} "
                  f"NRMSE {b['current_nrmse']:.4f}->{a['current_nrmse']:.4f}  lift "
                  f"{b['lift_rms_m'] * 1e6:6.2f}->{a['lift_rms_m'] * 1e6:5.2f} um  t_open "
                  f"{b['opening_time_error_s'] * 1e6:6.2f}->{a['opening_time_error_s'] * 1e6:5.2f} us"
                  f"  t_close {b['closing_time_error_s'] * 1e6:6.2f}->"
                  f"{a['closing_time_error_s'] * 1e6:5.2f} us  W {b['bouncing_energy_error']:.2e}->"
                  f"{a['bouncing_energy_error']:.2e}  unexplained={row['unexplained']} "
                  f"({row['wall_s']} s)", flush=True)
    if out_path:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


# --------------------------------------------------------------------------- --foreign

#: Parameters the fitted model and the truth injector share one to one
#: (fitted name -> truth summary / mechanics field).
SHARED = {"coil.r20_ohm": ("coil", "r20_ohm"), "coil.n_turns": ("magnetics", "n_turns"),
          "mechanics.stroke_m": ("mechanics", "stroke_m"),
          "mechanics.mass_kg": ("mechanics", "mass_kg"),
          "mechanics.k_spring_N_per_m": ("mechanics", "k_spring_N_per_m"),
          "mechanics.f_preload_N": ("mechanics", "preload_N"),
          "mechanics.k_gas_N_per_bar": ("mechanics", "k_gas_N_per_bar"),
          "mechanics.k_damping_Ns_per_m": ("mechanics", "damping_Ns_per_m"),
          "mechanics.k_res_upper": ("mechanics", "e_pole"),
          "mechanics.k_res_lower": ("mechanics", "e_seat")}
LIBRARY = ("eddy_current", "stop_adhesion", "lift_dependent_gas_force", "hysteresis",
           "flux_leakage")


def _on_grid(spec, rate: float = 100e3):
    """The event with its drive edges on the acquisition grid, each edge exactly at its
    sample (``truth_injector.on_grid``; the rounding written here before left the sum
    brake start + width one ulp after its sample on 0-4 of 36 edges per injector, which
    the reader then put one sample late)."""
    from truth_injector import on_grid
    return on_grid(spec, rate)


def _foreign_cases(n: int, with_effects: bool, current_only: int, first: int = 0,
                   effect_cases: int = 1, effect_first: int = 0) -> list[dict]:
    import numpy as np
    seeds = range(first, first + n)
    cases = [{"case": f"effect-free #{k}", "seed": k, "effect": None, "levels": 0.0, "lift": True}
             for k in seeds]
    cases += [{"case": f"current only #{k}", "seed": k, "effect": None, "levels": 0.0,
               "lift": False} for k in seeds[:max(current_only, 0)]]
    if with_effects:
        for k in range(effect_first, effect_first + effect_cases):
            # case k of every effect: its own injectors and strengths (k = 0: the first
            # benchmark's, seeds 100-104 and the strengths of generator 10)
            rng = np.random.default_rng(10 + k)
            for j, name in enumerate(LIBRARY):
                cases.append({"case": name if k == 0 else f"{name} #{k}",
                              "seed": 100 + j if k == 0 else 200 + 10 * k + j, "effect": name,
                              "levels": float(rng.uniform(5.0, 30.0)), "lift": True})
        if effect_first == 0:
            cases.append({"case": "outside: elastic pole stop", "seed": 120,
                          "effect": "elastic_pole_stop", "levels": 10.0, "lift": True})
    return cases


def _run_foreign_case(case: dict, events: int, tmp: Path) -> dict:
    import math

    from bench_tool.identify.pipeline import IdentifyOptions, identify
    from truth_injector import (draw_events, draw_injector, knob_for_noise_levels,
                                simulate_events, write_case)

    seed = case["seed"]
    draw = draw_injector(seed, sense_stage=bool(seed % 2))
    inj = draw.injector
    specs = [_on_grid(s) for s in draw_events(inj, events, seed)]
    knob = None
    if case["effect"]:
        knob = knob_for_noise_levels(inj, specs, case["effect"], case["levels"], rel_tol=0.15)
        inj = inj.with_effect(case["effect"], knob)
    path = tmp / f"case{seed}{'' if case['lift'] else '_i'}.csv"
    write_case(path, inj, specs, seed, traces=simulate_events(inj, specs), with_lift=case["lift"])
    t0, c0 = time.perf_counter(), time.process_time()
    r = identify([path], options=IdentifyOptions(progress=False))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    d = r.to_dict()
    noise_i, noise_x = 5e-3, 1e-6
    row = {**case, "knob": knob, "sense_stage": bool(seed % 2), "added": d["added_effects"],
           "partial": d.get("partial_candidate"),
           "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "unexplained": d["unexplained"],
           "not_identified": sorted(d["not_identified"]),
           "poorly_identified": sorted(d["poorly_identified"])}
    for k in ("before", "after"):
        a = d[k]
        row[f"{k}_current"] = a["current_rms_A"] / noise_i
        row[f"{k}_lift"] = a["lift_rms_m"] / noise_x if a["lift_rms_m"] is not None else None
    params = d["parameters"]
    truth = {name: getattr(getattr(inj, group), attr) for name, (group, attr) in SHARED.items()}
    row["stroke_err_pct"] = 100 * (params["mechanics.stroke_m"]["value"] / truth["mechanics.stroke_m"] - 1)
    row["r20_err_pct"] = 100 * (params["coil.r20_ohm"]["value"] / truth["coil.r20_ohm"] - 1)
    # every fitted shared parameter's error: what the current-only naming is judged against
    row["err_pct"] = {name: 100 * (params[name]["value"] / v - 1) for name, v in truth.items()
                      if v and params.get(name, {}).get("free")}
    covered, half = {}, {}
    for name, v in truth.items():
        ci = params.get(name, {}).get("ci95")
        if ci and all(map(math.isfinite, ci)):
            covered[name] = bool(ci[0] <= v <= ci[1])
            value = params[name]["value"]
            half[name] = 100 * (ci[1] - ci[0]) / 2 / abs(value) if value else math.inf
    row["covered"] = covered
    row["half_width_pct"] = half
    row["interval_method"] = d["fit"]["after"].get("interval_method", "")
    w = d.get("where_it_showed")
    if w:
        ch = "lift" if w.get("lift_excess_before") and case["effect"] in (
            "stop_adhesion", "lift_dependent_gas_force") else "current"
        b, a = w.get(f"{ch}_excess_before"), w.get(f"{ch}_excess_after")
        row["where_cut"] = (b / a if a else math.inf) if b else None
    b = d.get("base_fit") or {}
    row["base_fit"] = {k: b.get(k) for k in (
        "starts_tried", "retried", "sse_per_sample", "far_from_noise", "short_sse_per_sample_min",
        "short_sse_per_sample_median", "short_sse_per_sample_max", "wall_s", "cpu_s",
        "wall_s_all_descriptions", "cpu_s_all_descriptions",
        "held_out_sse_per_sample_by_description")}
    row["magnetics"] = " | ".join(n for n in d["notes"] if n.startswith("magnetic description"))
    return row


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def foreign(n: int, events: int, with_effects: bool, current_only: int,
            out_path: Path | None, first: int = 0, effect_cases: int = 1,
            effect_first: int = 0) -> int:
    """The loop on injectors of the independent truth family (see the module docstring)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    cases = _foreign_cases(n, with_effects, current_only, first, effect_cases, effect_first)
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), console=Console(stderr=True)) as bar:
        task = bar.add_task("foreign injectors", total=len(cases))
        for case in cases:
            bar.update(task, description=f"{case['case']:28s}")
            rows.append(_run_foreign_case(case, events, Path(tmp)))
            r = rows[-1]
            bar.console.print(
                f"{r['case']:28s} sense={'y' if r['sense_stage'] else 'n'} "
                f"I {_fmt(r['before_current'])}->{_fmt(r['after_current'])}  "
                f"x {_fmt(r['before_lift'])}->{_fmt(r['after_lift'])} (noise levels)  "
                f"stroke {r['stroke_err_pct']:+.2f} %  R20 {r['r20_err_pct']:+.2f} %  "
                f"added {','.join(r['added']) or '-'}  cover "
                f"{sum(r['covered'].values())}/{len(r['covered'])}  base SSE/n "
                f"{_fmt(r['base_fit']['sse_per_sample'], '.3g')} from "
                f"{r['base_fit']['starts_tried']} starts ({_fmt(r['base_fit']['cpu_s'], '.0f')} s "
                f"CPU)  {r['wall_s']} s ({r['cpu_s']} s CPU)")
            bar.advance(task)
            # written after every case: a run stopped half-way keeps what it measured
            _write(out_path, rows, _foreign_summary(rows, time.perf_counter() - t_all))
    summary = _foreign_summary(rows, time.perf_counter() - t_all)
    for line in summary["lines"]:
        print(line)
    _write(out_path, rows, summary)
    return 0


def _write(out_path: Path | None, rows: list[dict], summary: dict) -> None:
    if out_path:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps({"rows": rows, "summary": summary}, indent=2) + "\n",
                            encoding="utf-8")


def summarise(paths: list[Path], out_path: Path | None) -> int:
    """The summary of the rows of several ``--foreign`` JSON files (a run in chunks)."""
    rows, total = [], 0.0
    for p in paths:
        try:
            got = json.loads(p.read_text(encoding="utf-8"))
            rows += got["rows"]
            total += float(got["summary"]["total_s"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"bench_identify: {p}: not a --foreign result ({exc})", file=sys.stderr)
            return 2
    summary = _foreign_summary(rows, total)
    for line in summary["lines"]:
        print(line)
    _write(out_path, rows, summary)
    return 0


def _foreign_summary(rows: list[dict], total_s: float) -> dict:
    import numpy as np

    free = [r for r in rows if r["effect"] is None and r["lift"]]
    ok = [r for r in free if r["after_current"] <= 2 and (r["after_lift"] or 0) <= 2]
    cov = [v for r in free for v in r["covered"].values()]
    half = [v for r in free for v in r.get("half_width_pct", {}).values()]
    lib = [r for r in rows if r["effect"] in LIBRARY]
    named = [r for r in lib if r["added"][:1] == [r["effect"]]]
    out = [r for r in rows if r["effect"] == "elastic_pole_stop"]
    cur = [r for r in rows if not r["lift"]]
    # current only: the fitted shared parameters far off the truth (> 20 %) and right (<= 10 %),
    # (named, of)
    judged = {"far": [0, 0], "right": [0, 0]}
    for r in cur:
        said = set(r["not_identified"]) | set(r["poorly_identified"])
        for name, err in r.get("err_pct", {}).items():
            kind = "far" if abs(err) > 20 else "right" if abs(err) <= 10 else None
            if kind:
                judged[kind][0] += name in said
                judged[kind][1] += 1
    s = {
        "effect_free": len(free), "effect_free_at_2x_noise": len(ok),
        "stroke_within_3pct": sum(abs(r["stroke_err_pct"]) <= 3 for r in free),
        "r20_within_2pct": sum(abs(r["r20_err_pct"]) <= 2 for r in free),
        "effect_free_nothing_added": sum(not r["added"] for r in free),
        "coverage": (sum(cov) / len(cov)) if cov else None, "coverage_n": len(cov),
        "median_half_width_pct": float(np.median(half)) if half else None,
        "interval_method": next((r["interval_method"] for r in free if r.get("interval_method")), ""),
        "library_cases": len(lib), "library_named_right": len(named),
        "library_cut_3x": sum((r.get("where_cut") or 0) >= 3 for r in named),
        "library_by_effect": {e: {"cases": sum(r["effect"] == e for r in lib),
                                  "named_right": sum(r["effect"] == e for r in named),
                                  "cut": [r.get("where_cut") for r in lib if r["effect"] == e]}
                              for e in LIBRARY if any(r["effect"] == e for r in lib)},
        "outside_cases": len(out), "outside_claimed": sum(bool(r["added"]) for r in out),
        "current_only": len(cur),
        "current_only_named_unidentified": sum(bool(r["not_identified"] or r["poorly_identified"])
                                               for r in cur),
        "current_only_far_off_named": judged["far"],
        "current_only_right_named": judged["right"],
        "max_case_s": max((r["wall_s"] for r in rows), default=0.0),
        "max_case_cpu_s": max((r["cpu_s"] for r in rows), default=0.0),
        # with every magnetic description fitted, the base stage is all of them
        "max_base_fit_cpu_s": max((b.get("cpu_s_all_descriptions") or b.get("cpu_s") or 0.0
                                   for b in (r.get("base_fit", {}) for r in rows)), default=0.0),
        "base_fit_far_from_noise": sum(bool(r.get("base_fit", {}).get("far_from_noise"))
                                       for r in free),
        "base_fit_retried": sum(bool(r.get("base_fit", {}).get("retried")) for r in rows),
        "load_average": os.getloadavg()[0], "total_s": round(total_s, 1),
    }
    lines = [
        f"effect-free: {s['effect_free_at_2x_noise']}/{s['effect_free']} at <= 2x noise "
        f"(current and lift); stroke within 3 %: {s['stroke_within_3pct']}/{s['effect_free']}; "
        f"R20 within 2 %: {s['r20_within_2pct']}/{s['effect_free']}; nothing added: "
        f"{s['effect_free_nothing_added']}/{s['effect_free']}",
        f"interval coverage (shared parameters, effect-free): "
        f"{_fmt(s['coverage'], '.0%')} of {s['coverage_n']}, median half-width "
        f"{_fmt(s['median_half_width_pct'], '.1f')} % of the value ({s['interval_method'] or '-'})",
        f"library effects named right: {s['library_named_right']}/{s['library_cases']} "
        f"(cut >= 3x where it shows: {s['library_cut_3x']})",
        *(f"  {e}: named right {v['named_right']}/{v['cases']}, cut where it shows "
          + ", ".join(_fmt(c, '.2g') + "x" if c is not None else "-" for c in v["cut"])
          for e, v in s["library_by_effect"].items()),
        f"outside the library: claimed {s['outside_claimed']}/{s['outside_cases']}",
        f"current only: {s['current_only_named_unidentified']}/{s['current_only']} name "
        f"parameters they cannot identify; fitted shared parameters > 20 % off the truth named "
        f"{judged['far'][0]}/{judged['far'][1]}, within 10 % named {judged['right'][0]}/"
        f"{judged['right'][1]}",
        f"base fit: far above the noise (SSE/n > 3) on {s['base_fit_far_from_noise']}/"
        f"{s['effect_free']} effect-free, retried with more starts in {s['base_fit_retried']} "
        f"cases; slowest base fit {s['max_base_fit_cpu_s']:.0f} s CPU (target < 60 s per fit)",
        f"slowest case {s['max_case_s']:.0f} s wall, {s['max_case_cpu_s']:.0f} s CPU (target "
        f"< 5 min per loop); whole run {s['total_s']:.0f} s; load average "
        f"{s['load_average']:.1f} on {os.cpu_count()} cores",
    ]
    s["lines"] = lines
    return s


if __name__ == "__main__":
    sys.exit(main())
