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

Usage: ``scripts/bench_observer.py [--seeds N] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ecu_emulator.controller.acquisition import Acquisition, AcquisitionConfig
from ecu_emulator.controller.observer import (AutoZero, ObserverConfig, PositionObserver,
                                              TemperatureObserver, lift_error_stats)
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_batch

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
        ev, temp.resistance_ohm)
    st = lift_error_stats(trace.t_s, trace.lift_m, rec, tuple(im.t_s for im in trace.impacts[:4]))
    return {"rms_um": st["rms_m"] * 1e6, "max_um": st["max_abs_m"] * 1e6,
            "at_impacts_um": [e * 1e6 for e in st["at_impacts_m"]],
            "w16_open": rec.bouncing_energy("pole"), "w16_close": rec.bouncing_energy("seat"),
            "t_est_C": temp.estimate_C}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8, help="ADC noise seeds per case (default 8)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ns = ap.parse_args(argv)
    if ns.out is not None and not ns.out.parent.is_dir():
        print(f"bench_observer: cannot write {ns.out}: no directory {ns.out.parent}", file=sys.stderr)
        return 2
    if ns.seeds < 1:
        print("bench_observer: --seeds must be >= 1", file=sys.stderr)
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
