#!/usr/bin/env python3
"""Benchmark of the plant integrator (issue: plant speed targets).

Measures in one run: injection events per second of the fast integrator on
one core (single events and the batch kernel pinned to one thread), the same
on all cores, and of the solve_ivp reference at matched accuracy; the
speed-up; the accuracy of both against a tight reference (rtol 1e-12); and
the first-call compile time in a fresh process with an empty numba cache.

    scripts/bench_plant.py [--events 2000] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numba
import numpy as np
from rich.console import Console
from rich.table import Table

from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_batch, simulate_event
from ecu_emulator.plant.reference import simulate_event_reference

TARGET_EVENTS_PER_S = 2000.0
TARGET_SPEEDUP = 30.0


def cases(n: int, seed: int = 1) -> list[tuple[OperatingPoint, DrivePattern]]:
    """Operating points over the envelope, half of them with brake pulses."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n):
        op = OperatingPoint(rng.uniform(9, 16), rng.uniform(4, 11), rng.uniform(-20, 120))
        pat = DrivePattern()
        if j % 2:
            pat = pat.with_brakes(rng.uniform(1.0e-3, 1.6e-3), rng.uniform(0.05e-3, 0.4e-3),
                                  rng.uniform(0.2e-3, 1.0e-3), rng.uniform(0.05e-3, 0.6e-3))
        out.append((op, pat))
    return out


def errors(trace, truth) -> tuple[float, float]:
    """(max impact-time error [s], max relative bouncing-energy error [-]) against ``truth``."""
    sig = lambda tr: [im for im in tr.impacts if abs(im.v_before_m_s) > 0.02]
    a, b = sig(trace), sig(truth)
    dt = max((abs(x.t_s - y.t_s) for x, y in zip(a, b)), default=0.0)
    if len(a) != len(b):
        dt = float("inf")
    de = max(abs(trace.bouncing_energy(s) - truth.bouncing_energy(s)) / max(truth.bouncing_energy(s), 1e-9)
             for s in ("pole", "seat"))
    return dt, de


def compile_time_s() -> float:
    """First call (compile + one event) in a fresh interpreter with an empty numba cache."""
    code = ("import time; t=time.perf_counter(); from ecu_emulator.plant import simulate_event, "
            "default_injector; simulate_event(default_injector()); print(time.perf_counter()-t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                             check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=2000, help="events per speed measurement")
    ap.add_argument("--accuracy-cases", type=int, default=8)
    ap.add_argument("--out", help="write the results as JSON to this file")
    args = ap.parse_args(argv)
    console = Console(width=max(Console().width, 120))
    params = default_injector()
    t_compile = compile_time_s()

    # accuracy: fast and reference (at several tolerances) against a tight reference
    acc_cases = cases(args.accuracy_cases)
    truths = [simulate_event_reference(params, op, pat, rtol=1e-12) for op, pat in acc_cases]
    fast_err = [errors(simulate_event(params, op, pat), tr) for (op, pat), tr in zip(acc_cases, truths)]
    fast_dt, fast_de = max(e[0] for e in fast_err), max(e[1] for e in fast_err)
    matched_rtol, ref_dt, ref_de = 1e-10, None, None
    for rtol in (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        errs = [errors(simulate_event_reference(params, op, pat, rtol=rtol), tr)
                for (op, pat), tr in zip(acc_cases, truths)]
        ref_dt, ref_de = max(e[0] for e in errs), max(e[1] for e in errs)
        if ref_dt <= max(fast_dt, 1e-9) and ref_de <= max(fast_de, 1e-9):
            matched_rtol = rtol
            break

    # speed of the fast integrator
    speed_cases = cases(64, seed=2)
    ops = [c[0] for c in speed_cases] * (args.events // 64 + 1)
    pats = [c[1] for c in speed_cases] * (args.events // 64 + 1)
    ops, pats = ops[:args.events], pats[:args.events]
    t0 = time.perf_counter()
    for op, pat in zip(ops, pats):
        simulate_event(params, op, pat)
    single_eps = len(ops) / (time.perf_counter() - t0)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    simulate_batch(params, ops[:4], pats[:4])
    t0 = time.perf_counter()
    simulate_batch(params, ops, pats)
    batch1_eps = len(ops) / (time.perf_counter() - t0)
    numba.set_num_threads(threads)
    t0 = time.perf_counter()
    simulate_batch(params, ops, pats)
    batch_all_eps = len(ops) / (time.perf_counter() - t0)

    # speed of the reference at matched accuracy
    n_ref = 20
    t0 = time.perf_counter()
    for op, pat in speed_cases[:n_ref]:
        simulate_event_reference(params, op, pat, rtol=matched_rtol)
    ref_eps = n_ref / (time.perf_counter() - t0)

    events_per_s = max(single_eps, batch1_eps)
    result = {
        "events_per_s": events_per_s,
        "events_per_s_single_call": single_eps,
        "events_per_s_batch_one_thread": batch1_eps,
        "events_per_s_batch_all_cores": batch_all_eps,
        "cores": threads,
        "reference_events_per_s": ref_eps,
        "reference_rtol_matched": matched_rtol,
        "speedup": events_per_s / ref_eps,
        "max_impact_time_error_us": fast_dt * 1e6,
        "energy_rel_error": fast_de,
        "reference_max_impact_time_error_us": ref_dt * 1e6,
        "reference_energy_rel_error": ref_de,
        "first_call_compile_s": t_compile,
        "event_record_ms": DrivePattern().t_end_s * 1e3,
        "targets": {"events_per_s": TARGET_EVENTS_PER_S, "speedup": TARGET_SPEEDUP},
    }
    table = Table(title="Plant integrator (one event = switch-on to end of record, "
                        f"{result['event_record_ms']:.1f} ms at 100 kHz)")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    table.add_row("fast, one core, single calls (events/s)", f"{single_eps:,.0f}", f">= {TARGET_EVENTS_PER_S:,.0f}")
    table.add_row("fast, one core, batch kernel (events/s)", f"{batch1_eps:,.0f}", f">= {TARGET_EVENTS_PER_S:,.0f}")
    table.add_row(f"fast, {threads} cores, batch kernel (events/s)", f"{batch_all_eps:,.0f}", "")
    table.add_row(f"solve_ivp reference, rtol {matched_rtol:g} (events/s)", f"{ref_eps:,.1f}", "")
    table.add_row("speed-up (one core vs reference)", f"{result['speedup']:,.0f}x", f">= {TARGET_SPEEDUP:.0f}x")
    table.add_row("fast: max impact-time error (us)", f"{fast_dt * 1e6:.3f}", "< 1")
    table.add_row("fast: max energy error (%)", f"{fast_de * 100:.3f}", "< 1")
    table.add_row(f"reference rtol {matched_rtol:g}: impact error (us) / energy error (%)",
                  f"{ref_dt * 1e6:.3f} / {ref_de * 100:.3f}", "")
    console.print(table)
    console.print(f"first-call compile time (fresh process, empty cache): {t_compile:.1f} s")
    ok = events_per_s >= TARGET_EVENTS_PER_S and result["speedup"] >= TARGET_SPEEDUP
    console.print("targets met" if ok else "TARGETS NOT MET")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=2)
        console.print(f"wrote {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
