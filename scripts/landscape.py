#!/usr/bin/env python3
"""The brake-pulse landscape: the paper's Fig. 9 on this plant.

Sweeps (t_p, t_b) of the opening brake and of the closing brake at the
default operating point (each with the other brake off), writes the
bouncing-energy maps as PNG and CSV, refines around the best point, and
prints the best patterns with their impact velocities and energies against
no brake pulse. It proves the controller has something to find: a region
where the needle lands at least ten times slower than without a brake.

One task per sweep row (one t_p, every t_b;
:mod:`ecu_emulator.studies.landscape`) on the study engine: a LocalCluster
of ``--workers`` processes on 127.0.0.1 (default: one per core),
``--workers 0`` serially in this process, or a running Dask cluster with
``--scheduler ADDRESS``; the maps are the same bit for bit on every path. A
failed row is named (exit 1); after Ctrl-C the rows done so far are in the
CSV (the others empty) and the JSON says ``"complete": false`` (exit 130).

    scripts/landscape.py [--out-dir results/landscape] [--step-us 20] [--json FILE]
        [--scheduler ADDRESS] [--workers W]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_event  # noqa: E402
from ecu_emulator.studies.engine import EngineConfig, EngineError, open_client  # noqa: E402
from ecu_emulator.studies.landscape import sweep_study  # noqa: E402

STOPS = {
    # stop: (t_p range [s], t_b range [s]) of the coarse sweep
    "pole": ((0.6e-3, 1.9e-3), (0.0, 0.7e-3)),
    "seat": ((0.0, 1.6e-3), (0.0, 1.2e-3)),
}


class Interrupted(Exception):
    """A sweep stopped by Ctrl-C or a failed row (the maps are partial)."""

    def __init__(self, code: int, maps: tuple[np.ndarray, np.ndarray]) -> None:
        super().__init__(code)
        self.code, self.maps = code, maps


def sweep(params, op, base, stop, tp_values, tb_values, engine, client):
    """Energy and first-impact speed over a (t_p, t_b) grid; NaN where
    invalid (or not done). Interrupted after Ctrl-C or a failed row (the
    maps so far in its ``maps``)."""
    w, v, res = sweep_study(params, op, base, stop, tp_values, tb_values, engine, client)
    for o in res.failures:
        print(f"landscape: {stop} row t_p = {tp_values[o.index] * 1e6:.1f} us failed: {o.error}",
              file=sys.stderr)
    if not res.ok:
        raise Interrupted(130 if not res.complete else 1, (w, v))
    return w, v


def _write_csv(path: Path, tp, tb, w, v) -> None:
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["t_p_us", "t_b_us", "W", "impact_velocity_m_s"])
        for i, a in enumerate(tp):
            for j, b in enumerate(tb):
                wr.writerow([f"{a * 1e6:.1f}", f"{b * 1e6:.1f}", f"{w[i, j]:.6g}", f"{v[i, j]:.6g}"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="results/landscape")
    ap.add_argument("--step-us", type=float, default=20.0, help="coarse grid step")
    ap.add_argument("--json", help="write the summary as JSON to this file")
    ap.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786)")
    ap.add_argument("--workers", type=int, default=None,
                    help="LocalCluster worker processes (default: one per core; 0 = serial)")
    args = ap.parse_args(argv)
    if args.workers is not None and (args.workers < 0 or args.scheduler is not None):
        print("landscape: --workers must be >= 0 and does not go with --scheduler", file=sys.stderr)
        return 2
    engine = EngineConfig(args.scheduler, args.workers)
    try:
        with contextlib.nullcontext() if engine.serial else open_client(engine) as client:
            return _landscape(args, engine, client)
    except EngineError as exc:
        print(f"landscape: {exc}", file=sys.stderr)
        return 3


def _landscape(args: argparse.Namespace, engine: EngineConfig, client) -> int:
    """The sweeps, maps, table and JSON (see the module docstring)."""
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    console = Console(width=max(Console().width, 120))
    params, op, base = default_injector(), OperatingPoint(), DrivePattern()
    free = simulate_event(params, op, base)
    summary = {"operating_point": vars(op), "stops": {}}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    step = args.step_us * 1e-6
    for ax, (stop, (tp_rng, tb_rng)) in zip(axes, STOPS.items()):
        tp = np.arange(tp_rng[0], tp_rng[1] + 1e-12, step)
        tb = np.arange(tb_rng[0] + step, tb_rng[1] + 1e-12, step)
        try:
            w, v = sweep(params, op, base, stop, tp, tb, engine, client)
        except Interrupted as exc:
            _write_csv(out / f"landscape_{stop}.csv", tp, tb, *exc.maps)
            if args.json:
                Path(args.json).write_text(json.dumps(dict(summary, complete=False), indent=2))
            print(f"landscape: {stop} sweep incomplete; rows done are in "
                  f"{out / f'landscape_{stop}.csv'}", file=sys.stderr)
            return exc.code
        _write_csv(out / f"landscape_{stop}.csv", tp, tb, w, v)
        i, j = np.unravel_index(np.nanargmin(w), w.shape)
        # refine around the coarse optimum on a 1 us grid (the valley is narrow)
        fine_tp = np.arange(tp[i] - 2 * step, tp[i] + 2 * step + 1e-12, 1e-6)
        fine_tb = np.arange(max(tb[j] - 2 * step, 1e-6), tb[j] + 2 * step + 1e-12, 1e-6)
        try:
            wf, vf = sweep(params, op, base, stop, fine_tp, fine_tb, engine, client)
        except Interrupted as exc:
            if args.json:
                Path(args.json).write_text(json.dumps(dict(summary, complete=False), indent=2))
            print(f"landscape: {stop} refine incomplete", file=sys.stderr)
            return exc.code
        fi, fj = np.unravel_index(np.nanargmin(wf), wf.shape)
        w0 = free.bouncing_energy(stop)
        v0 = abs(free.first_impact(stop).v_before_m_s)
        soft = np.nansum(np.concatenate([v.ravel(), vf.ravel()]) <= v0 / 10)
        best = {
            "t_p_us": fine_tp[fi] * 1e6, "t_b_us": fine_tb[fj] * 1e6,
            "W": float(wf[fi, fj]), "impact_velocity_m_s": float(vf[fi, fj]),
            "W_no_brake": w0, "impact_velocity_no_brake_m_s": v0,
            "min_impact_velocity_m_s": float(np.nanmin(np.concatenate([v.ravel(), vf.ravel()]))),
            "grid_points_with_10x_softer_landing": int(soft),
        }
        summary["stops"][stop] = best
        mesh = ax.pcolormesh(tb * 1e6, tp * 1e6, np.log10(w), shading="auto", cmap="viridis")
        ax.plot(best["t_b_us"], best["t_p_us"], "r+", ms=14, mew=2)
        fig.colorbar(mesh, ax=ax, label="log10 W")
        ax.set_xlabel("brake width t_b [us]")
        ax.set_ylabel("brake position t_p [us]" + (" after switch-on" if stop == "pole" else " after switch-off"))
        ax.set_title(f"{'opening' if stop == 'pole' else 'closing'} brake: bouncing energy")
    fig.suptitle(f"Brake-pulse landscape at {op.u_supply_V} V, {op.p_gas_bar} bar, {op.coil_temp_C} degC")
    fig.tight_layout()
    fig.savefig(out / "landscape.png", dpi=110)
    table = Table(title="Best brake pulses at the default operating point (12 V, 9.3 bar, 5.3 ohm)")
    for col in ("stop", "t_p (us)", "t_b (us)", "W", "W no brake", "impact v (m/s)", "v no brake (m/s)",
                "points >=10x softer"):
        table.add_column(col, justify="right")
    for stop, b in summary["stops"].items():
        table.add_row("opening (pole)" if stop == "pole" else "closing (seat)", f"{b['t_p_us']:.0f}",
                      f"{b['t_b_us']:.0f}", f"{b['W']:.2e}", f"{b['W_no_brake']:.2e}",
                      f"{b['impact_velocity_m_s']:.3f}", f"{b['impact_velocity_no_brake_m_s']:.3f}",
                      str(b["grid_points_with_10x_softer_landing"]))
    console.print(table)
    console.print(f"maps: {out / 'landscape.png'}, {out / 'landscape_pole.csv'}, {out / 'landscape_seat.csv'}")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(summary, complete=True), indent=2))
    ok = all(b["grid_points_with_10x_softer_landing"] > 0 for b in summary["stops"].values())
    console.print("a 10x softer landing exists at both stops" if ok else "NO 10x SOFTER LANDING FOUND")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
