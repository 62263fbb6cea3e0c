#!/usr/bin/env python3
"""Benchmark of the fleet study on dask.distributed (issue 11's acceptance).

Runs the same fleet (``--injectors`` injectors, the default schedule 12 ->
13.5 -> 10 V with ``--cycles`` cycles each, the fleet's W_best search) on a
LocalCluster of 1 and of 2 worker processes (127.0.0.1, one thread and one
numba thread each; the workers are warmed up first, so the compiled plant
is loaded before the clock starts), and reports:

* ``engine``: "dask.distributed <version>";
* ``injectors``, ``wall_s`` per worker count (the study only, cluster
  start-up in ``startup_s``; the median over ``--repeats`` pairs of runs,
  every run in ``wall_s_runs``);
* ``identical``: the per-injector results of every run, on 1 and on 2
  workers, are equal;
* ``speedup``: wall time on 1 worker / on 2 workers, the median of the
  pairs' ratios (``speedups``; the pairs alternate which runs first);
* ``ms_per_cylinder_cycle``: ``Ecu.step()`` of the default four-cylinder
  ECU timed in this process, per cylinder and engine cycle (the
  measurement of ``scripts/bench_step.py``);
* ``cost``: per injector and per injector x operating point [core-s], and
  the share of the W_best search in it (one injector timed in this process);
* ``estimate_10k_x_10_in_1h``: the worker cores needed for 10,000 injectors
  x 10 operating points in one hour at the measured cost per injector x
  operating point and the measured parallel efficiency (speedup / 2).

Usage: ``scripts/bench_fleet.py [--out FILE.json] [--injectors N] [--cycles K]
[--repeats R]`` (the default, 3 pairs of runs of 16 injectors x 3 points x 30
cycles, takes about five minutes on a quiet 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

from ecu_emulator.ecu import warm_up
from ecu_emulator.ecu_types import PulsePatternUs
from ecu_emulator.studies.engine import EngineConfig, engine_name, open_client, run_study
from ecu_emulator.studies.fleet import (FleetSpec, InjectorTask, run_schedule, default_steps,
                                        injector_ecu, run_injector)
from ecu_emulator.studies.metrics import best_achievable

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_step import measure  # noqa: E402  (scripts/bench_step.py)

POINTS_TARGET, INJECTORS_TARGET, HOUR_S = 10, 10_000, 3600.0


def _warm(_: int = 0) -> float:
    """Load the compiled plant in a worker (one engine cycle)."""
    return warm_up()


def time_step() -> float:
    """ms per cylinder-cycle of ``Ecu.step()``: ``scripts/bench_step.py``'s
    measurement and verdict (the default ECU, 50 warm-up cycles, the median of
    5 repeats' medians over 200 cycles each), so both report one number."""
    return measure(cycles=200, warmup=50, repeats=5, seed=0)["ms_per_cylinder_cycle"][
        "median_of_repeats"]


def time_parts(spec: FleetSpec) -> dict:
    """One injector in this process: closed-loop and W_best seconds."""
    ecu = injector_ecu(spec, 0)
    t0 = time.perf_counter()
    points = run_schedule(ecu, spec)
    t_loop = time.perf_counter() - t0
    pattern = ecu.drive_pattern(PulsePatternUs(0.0, 0.0, 0.0, 0.0))
    t0 = time.perf_counter()
    for pt in points:
        best_achievable(ecu.plants[0], pt.op, pattern, spec.space, ecu.config.gas_ripple_rel)
    t_best = time.perf_counter() - t0
    return {"closed_loop_s": t_loop, "w_best_s": t_best, "points": len(points),
            "w_best_share": t_best / (t_best + t_loop)}


def run_on(workers: int, tasks: list) -> tuple[list, float, float]:
    """(values, study wall s, cluster start-up s) on a LocalCluster."""
    t0 = time.perf_counter()
    with open_client(EngineConfig(workers=workers)) as client:
        client.wait_for_workers(workers, timeout=300)
        client.run(_warm)
        startup = time.perf_counter() - t0
        res = run_study(run_injector, tasks, EngineConfig(progress=True), name=f"{workers} worker(s)",
                        client=client)
    if not res.ok:
        raise SystemExit(f"bench_fleet: the study on {workers} worker(s) failed: "
                         f"{[o.error for o in res.failures] or 'interrupted'}")
    return res.values(), res.wall_s, startup


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--injectors", type=int, default=16,
                    help="injectors in the fleet (default 16: with fewer, the last task on one "
                         "worker while the other idles weighs on the speedup)")
    ap.add_argument("--cycles", type=int, default=30, help="cycles per operating point")
    ap.add_argument("--repeats", type=int, default=3,
                    help="pairs of runs on 1 and 2 workers (default 3; the speedup is the "
                         "median of the pairs')")
    ns = ap.parse_args(argv)
    if ns.injectors < 1 or ns.cycles < 1 or ns.repeats < 1:
        print("bench_fleet: --injectors, --cycles and --repeats must be >= 1", file=sys.stderr)
        return 2
    if ns.out is not None and not ns.out.parent.is_dir():
        print(f"bench_fleet: cannot write {ns.out}: no directory {ns.out.parent}", file=sys.stderr)
        return 2
    spec = FleetSpec(steps=default_steps(ns.cycles), seed=0)
    tasks = [InjectorTask(i, spec) for i in range(ns.injectors)]
    warm_up()
    print("timing Ecu.step and one injector in this process ...", flush=True)
    ms_cyl = time_step()
    parts = time_parts(spec)
    walls: dict[int, list[float]] = {1: [], 2: []}
    startups: dict[int, list[float]] = {1: [], 2: []}
    results: list[list] = []
    speedups = []
    for r in range(ns.repeats):
        # Alternate the order (1, 2), (2, 1), ...: a drift of the host's speed
        # over the run then moves the pairs' ratios both ways.
        for w in ((1, 2) if r % 2 == 0 else (2, 1)):
            print(f"repeat {r + 1} of {ns.repeats}: fleet of {ns.injectors} on {w} worker(s) ...",
                  flush=True)
            values, w_s, start_s = run_on(w, tasks)
            walls[w].append(w_s)
            startups[w].append(start_s)
            results.append(values)
        speedups.append(walls[1][-1] / walls[2][-1])
    # The verdict on the median of the pairs' speedups (as bench_step judges on
    # the median of its repeats): this host takes the CPU away in episodes.
    speedup = statistics.median(speedups)
    wall = {w: statistics.median(v) for w, v in walls.items()}
    per_injector = wall[1] / ns.injectors
    per_point = per_injector / parts["points"]
    efficiency = min(speedup / 2.0, 1.0)
    core_s = INJECTORS_TARGET * POINTS_TARGET * per_point
    out = {
        "engine": engine_name(), "injectors": ns.injectors,
        "schedule": f"12 -> 13.5 -> 10 V, {ns.cycles} cycles each",
        "repeats": ns.repeats,
        "wall_s": {str(w): wall[w] for w in wall},
        "wall_s_runs": {str(w): walls[w] for w in walls},
        "startup_s": {str(w): statistics.median(startups[w]) for w in startups},
        "identical": all(v == results[0] for v in results),
        "speedup": speedup, "speedups": speedups, "ms_per_cylinder_cycle": ms_cyl,
        "cost": {"core_s_per_injector": per_injector,
                 "core_s_per_injector_point": per_point, **parts},
        "estimate_10k_x_10_in_1h": {
            "core_s": core_s, "parallel_efficiency": efficiency,
            "worker_cores": math.ceil(core_s / HOUR_S / efficiency)},
    }
    from rich.console import Console
    from rich.table import Table
    t = Table(title=f"fleet benchmark ({out['engine']}, {ns.injectors} injectors, "
                    f"{out['schedule']})")
    for col in ("measure", "value"):
        t.add_column(col)
    for w in wall:
        t.add_row(f"wall, {w} worker(s)", ", ".join(f"{v:.1f}" for v in walls[w]) +
                  f" s (median {wall[w]:.1f} s; start-up {out['startup_s'][str(w)]:.1f} s)")
    t.add_row("identical on 1 and 2 workers (every run)", str(out["identical"]))
    t.add_row("speedup 2 vs 1 workers", f"{speedup:.2f} (median of "
              + ", ".join(f"{v:.2f}" for v in speedups) + ")")
    t.add_row("Ecu.step per cylinder-cycle", f"{ms_cyl:.2f} ms")
    t.add_row("cost per injector x operating point", f"{per_point:.2f} core-s "
              f"(W_best search {parts['w_best_share'] * 100:.0f} %)")
    t.add_row("10,000 injectors x 10 points in 1 h",
              f"{out['estimate_10k_x_10_in_1h']['worker_cores']} worker cores")
    Console().print(t)
    print(json.dumps(out, indent=1))
    if ns.out is not None:
        ns.out.write_text(json.dumps(out, indent=1))
        print(f"wrote {ns.out}")
    return 0 if out["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
