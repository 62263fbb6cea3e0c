#!/usr/bin/env python3
"""Benchmark of the measured-data loop (issue 6): a fit of 12 events at 100 kHz.

Emulates 12 bench events (default injector with a 3 % spread, an undeclared
eddy-current effect of 800 A/(Wb/s), 5 mA / 1 um noise, 8 ms records at
100 kHz), then times

1. ``fit``: the least-squares fit of the paper's model (14 free parameters,
   B-H and mechanics among them) to all 12 events (the issue's target:
   <= 60 s on this 2-core machine);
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

Usage: ``scripts/bench_identify.py [--out FILE.json] [--events N] [--sweep]
[--closed-loop EFFECT STRENGTH [--full-grid]]``.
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
    ns = ap.parse_args(argv)
    if ns.events < 3:
        print("bench_identify: --events must be >= 3", file=sys.stderr)
        return 2
    from bench_tool.identify.evaluate import Watchdog
    if ns.sweep:
        with Watchdog():
            return sweep(ns.events, ns.out)
    if ns.closed_loop:
        with Watchdog():
            return closed_loop(ns.closed_loop[0], float(ns.closed_loop[1]), ns.events, ns.out,
                               quick=not ns.full_grid)

    from bench_tool.identify.events import setup_event
    from bench_tool.identify.fit import Objective, Progress, fit
    from bench_tool.identify.measurement import read_measurement
    from bench_tool.identify.model import make_space
    from bench_tool.identify.pipeline import (IdentifyOptions, estimate_weights, identify,
                                              initialise_from_data)
    from bench_tool.identify.synth import SynthConfig, simulate_measurement
    from ecu_emulator.plant import default_injector, simulate_event

    simulate_event(default_injector())            # JIT warm-up
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.csv"
        cfg = SynthConfig(effect="eddy_current", strength=800.0, events=ns.events, seed=1)
        simulate_measurement(cfg, path)
        setups = [setup_event(e, path.name) for e in read_measurement(path)]
        n_samples = sum(s.t_s.size for s in setups)
        space = make_space()
        weights = estimate_weights(setups)
        initialise_from_data(space, setups)
        obj = Objective(space, setups, weights)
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
        "fit_sse_per_sample": res.sse / res.n_obs,
        "identify_s": round(t_identify, 2), "identify_added_effects": result.added_effects,
        "target_s": TARGET_S, "fit_within_target": t_fit <= TARGET_S,
    }
    print(f"fit of {ns.events} events ({n_samples} samples at 100 kHz, {len(res.names)} free "
          f"parameters): {t_fit:.1f} s ({res.nfev} evaluations, {res.njev} Jacobians) — target "
          f"<= {TARGET_S:.0f} s: {'met' if t_fit <= TARGET_S else 'MISSED'}")
    print(f"whole identify loop on the same file: {t_identify:.1f} s, added "
          f"{', '.join(result.added_effects) or 'nothing'}")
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


if __name__ == "__main__":
    sys.exit(main())
