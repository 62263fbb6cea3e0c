#!/usr/bin/env python3
"""Position observer against the true lift, and Eq. 16 against Eq. 15.

On the default plant at the default operating point (12 V, 9.3 bar,
58.7 degC), for a pattern without brake pulses and for a braked one (near
the optimum), over several seeds of the ADC noise:

* lift error of the reconstruction (RMS over the record, largest, and at
  the first impacts), ideal ADC / noisy ADC / noisy ADC with a +20 K error
  in the Eq. 14 temperature estimate (a 7 % coil-resistance error), with the
  default two-term drift correction and, for comparison, a plain linear one;
* the bouncing energies at both stops from the reconstructed lift (Eq. 16)
  and from the true lift (Eq. 15), same function and window.

With ``--scatter N`` also, on N injectors drawn from the manufacturing
scatter (the fleet study's injectors of seed ``--scatter-seed``), at each
injector's settled optimum (its W_best pattern, fired for ``--settle``
cycles and then measured for ``--cycles``, with the ECU's ADC noise and
rail-pressure ripple): per stop the ratio mean Eq. 16 / mean Eq. 15, its
median and worst over the injectors
(``ecu_emulator.studies.observer_accuracy``); JSON key ``"scatter"``.

Usage: ``scripts/bench_observer.py [--seeds N] [--scatter N] [--scatter-seed S]
[--settle N] [--cycles N] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ecu_emulator.controller.acquisition import Acquisition, AcquisitionConfig
from ecu_emulator.controller.observer import (AutoZero, ObserverConfig, PositionObserver,
                                              TemperatureObserver, lift_error_stats)
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_batch
from ecu_emulator.studies.observer_accuracy import ObserverCheck, check_injector, summarize_checks

PATTERNS = {
    "no brake": DrivePattern(),
    "braked (near optimum)": DrivePattern().with_brakes(1.45e-3, 0.27e-3, 0.97e-3, 0.60e-3),
}
CASES = (("ideal ADC", False, 0.0, "two-term"),
         ("noisy ADC", True, 0.0, "two-term"),
         ("noisy ADC, +20 K temperature error", True, 20.0, "two-term"),
         ("noisy ADC, +20 K, linear drift only", True, 20.0, "time"))


def evaluate(trace, noise: bool, bias_C: float, drift: str, seed: int) -> dict:
    """One reconstruction of one event (after 32 events of auto-zero)."""
    acq = Acquisition(1, AcquisitionConfig(noise=noise), seed=seed)
    az = AutoZero()
    for _ in range(32):
        ev = az.apply(acq.sample_event(0, trace))
    temp = TemperatureObserver(default_injector().coil, initial_C=20.0, bias_C=bias_C)
    temp.update(ev)
    rec = PositionObserver(config=ObserverConfig(drift_model=drift)).reconstruct(
        ev, temp.resistance_ohm, noise_var=az.noise_var)
    st = lift_error_stats(trace.t_s, trace.lift_m, rec, tuple(im.t_s for im in trace.impacts[:4]))
    return {"rms_um": st["rms_m"] * 1e6, "max_um": st["max_abs_m"] * 1e6,
            "at_impacts_um": [e * 1e6 for e in st["at_impacts_m"]],
            "w16_open": rec.bouncing_energy("pole"), "w16_close": rec.bouncing_energy("seat"),
            "t_est_C": temp.estimate_C}


def scatter(n: int, check: ObserverCheck, con) -> dict:
    """The scatter check of the module docstring on injectors 0..n-1; prints
    a table per injector and the summary when ``con`` (a rich console) is given."""
    t0 = time.perf_counter()
    results = []
    for i in range(n):
        results.append(check_injector(i, check))
        if con is None:
            print(f"bench_observer: scatter injector {i + 1} of {n} done", file=sys.stderr)
    summary = summarize_checks(results)
    summary.update(seed=check.seed, settle=check.settle, cycles=check.cycles,
                   run_s=time.perf_counter() - t0)
    if con is not None:
        from rich.table import Table
        t = Table(title=f"Eq. 16 / Eq. 15 at the settled optimum, {n} injectors from the scatter "
                        f"(seed {check.seed}; mean over {check.cycles} cycles after "
                        f"{check.settle}; W16 cv = std W16 / mean W15)")
        for col in ("injector", "R20 [ohm]", "W_best open", "W16/W15 open", "W16 cv open",
                    "W_best close", "W16/W15 close", "W16 cv close"):
            t.add_column(col, justify="right")
        for r in results:
            o, c = r["stops"]["opening"], r["stops"]["closing"]
            t.add_row(str(r["index"]), f"{r['injector']['r20_ohm']:.2f}", f"{o['w_best']:.2e}",
                      f"{o['ratio']:.2f}", f"{o['w16_cv']:.2f}", f"{c['w_best']:.2e}",
                      f"{c['ratio']:.2f}", f"{c['w16_cv']:.2f}")
        con.print(t)
        t = Table(title="summary over the scatter (limit: median within 1.3x either way)")
        for col in ("stop", "median W16/W15", "worst", "min", "max", "within 1.3x",
                    "median W16 cv"):
            t.add_column(col, justify="right")
        for stop in ("opening", "closing"):
            v = summary[stop]
            t.add_row(stop, f"{v['median_ratio']:.2f}", f"{v['worst_ratio']:.2f}",
                      f"{v['min_ratio']:.2f}", f"{v['max_ratio']:.2f}",
                      f"{v['within_1.3']} of {n}", f"{v['median_w16_cv']:.2f}")
        con.print(t)
        con.print(f"{summary['run_s']:.0f} s")
    return {"summary": summary, "injectors": results}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8, help="ADC noise seeds per case (default 8)")
    ap.add_argument("--scatter", type=int, default=0, metavar="N",
                    help="also check N injectors from the manufacturing scatter at their "
                         "settled optimum (default 0: off)")
    ap.add_argument("--scatter-seed", type=int, default=0, help="seed of the scatter (default 0)")
    ap.add_argument("--settle", type=int, default=ObserverCheck.settle,
                    help=f"cycles at the optimum before measuring (default {ObserverCheck.settle})")
    ap.add_argument("--cycles", type=int, default=ObserverCheck.cycles,
                    help=f"measured cycles per injector (default {ObserverCheck.cycles})")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ns = ap.parse_args(argv)
    if ns.out is not None and not ns.out.parent.is_dir():
        print(f"bench_observer: cannot write {ns.out}: no directory {ns.out.parent}", file=sys.stderr)
        return 2
    if ns.seeds < 1:
        print("bench_observer: --seeds must be >= 1", file=sys.stderr)
        return 2
    if ns.scatter < 0 or ns.settle < 0 or ns.cycles < 2:
        print("bench_observer: need --scatter >= 0, --settle >= 0 and --cycles >= 2",
              file=sys.stderr)
        return 2
    traces = dict(zip(PATTERNS, simulate_batch(default_injector(), [OperatingPoint()] * 2,
                                               list(PATTERNS.values()))))
    out = {}
    try:
        from rich.console import Console
        from rich.table import Table
        con = Console(width=170)
    except ImportError:  # pragma: no cover
        con = None
    for pname, tr in traces.items():
        w15 = {"open": tr.bouncing_energy("pole"), "close": tr.bouncing_energy("seat")}
        rows = []
        for cname, noise, bias, drift in CASES:
            res = [evaluate(tr, noise, bias, drift, s) for s in range(ns.seeds if noise else 1)]
            imp = np.array([r["at_impacts_um"] for r in res])
            row = {
                "case": cname,
                "rms_um_mean": float(np.mean([r["rms_um"] for r in res])),
                "rms_um_worst": float(np.max([r["rms_um"] for r in res])),
                "max_um_worst": float(np.max([r["max_um"] for r in res])),
                "impact_err_um_rms": float(np.sqrt(np.mean(imp ** 2))) if imp.size else 0.0,
                "impact_err_um_worst": float(np.max(np.abs(imp))) if imp.size else 0.0,
                "w15_open": w15["open"], "w15_close": w15["close"],
                "w16_open_mean": float(np.mean([r["w16_open"] for r in res])),
                "w16_open_std": float(np.std([r["w16_open"] for r in res])),
                "w16_close_mean": float(np.mean([r["w16_close"] for r in res])),
                "w16_close_std": float(np.std([r["w16_close"] for r in res])),
            }
            rows.append(row)
        out[pname] = rows
        if con is not None:
            t = Table(title=f"observer on the default plant, {pname} "
                            f"(W15 open {w15['open']:.2e}, close {w15['close']:.2e})")
            for col in ("case", "lift RMS [um]", "worst RMS", "worst |err|", "impacts RMS",
                        "impacts worst", "W16/W15 open", "W16/W15 close", "W16-W15 open",
                        "W16-W15 close"):
                t.add_column(col, justify="right")
            for r in rows:
                t.add_row(r["case"], f"{r['rms_um_mean']:.2f}", f"{r['rms_um_worst']:.2f}",
                          f"{r['max_um_worst']:.1f}", f"{r['impact_err_um_rms']:.2f}",
                          f"{r['impact_err_um_worst']:.2f}",
                          f"{r['w16_open_mean'] / r['w15_open']:.3f} +- "
                          f"{r['w16_open_std'] / r['w15_open']:.3f}",
                          f"{r['w16_close_mean'] / r['w15_close']:.3f} +- "
                          f"{r['w16_close_std'] / r['w15_close']:.3f}",
                          f"{r['w16_open_mean'] - r['w15_open']:+.1e}",
                          f"{r['w16_close_mean'] - r['w15_close']:+.1e}")
            con.print(t)
    if ns.scatter:
        out["scatter"] = scatter(ns.scatter, ObserverCheck(ns.scatter_seed, ns.settle, ns.cycles),
                                 con)
    if con is None:
        print(json.dumps(out, indent=1))
    if ns.out is not None:
        try:
            ns.out.write_text(json.dumps(out, indent=1))
        except OSError as exc:
            print(f"bench_observer: cannot write {ns.out}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
