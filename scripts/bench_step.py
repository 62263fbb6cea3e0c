#!/usr/bin/env python3
"""How long does ``Ecu.step()`` take? (issue 11: at most 0.6 ms per cylinder-cycle)

Steps ``Ecu(seed=--seed)`` in the default scenario (3000 rpm, closed loop
2-D, noise and scatter on) for ``--warmup`` cycles (JIT caches, the
optimisers' first iterations), then times ``--cycles`` cycles, ``--repeats``
times, and prints per four-cylinder cycle and per cylinder-cycle the median
and the 90th percentile of the wall time, and the split into the plant
(the ``simulate_batch`` call: compiled integrator and its packing) and the
controller (everything else in ``step``); the target is judged on the
median over the repeats of each repeat's median. The CPU time of the whole step
(all threads of this process) is reported too: on a loaded machine it is
the steadier number; numba's waiting worker threads count in it.

    scripts/bench_step.py [--cycles 500] [--warmup 50] [--repeats 5] [--seed 0]
                          [--threads N] [--strategy NAME] [--out FILE.json]

``--strategy`` steps the ECU with that search strategy in all eight
optimisers (``Ecu(strategy=NAME)``; default the project's): what each
strategy costs per engine cycle against the 40 ms a cycle lasts at 3000 rpm.

Pin it to cores when other work runs, e.g. ``taskset -c 0,1
.venv/bin/python scripts/bench_step.py``. Exit codes: 0 measured (whether
or not the target is met: ``meets_target`` says), 2 usage.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numba  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from ecu_emulator import ecu as ecu_module  # noqa: E402
from ecu_emulator.ecu import Ecu  # noqa: E402
from ecu_emulator.controller.strategies import DEFAULT_STRATEGY, STRATEGIES  # noqa: E402

TARGET_MS_PER_CYLINDER_CYCLE = 0.6


class _PlantTimer:
    """Wraps the Ecu module's ``simulate_batch`` and adds up its wall time."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.s = 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.inner(*args, **kwargs)
        finally:
            self.s += time.perf_counter() - t0


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def measure(cycles: int, warmup: int, repeats: int, seed: int,
            strategy: str = DEFAULT_STRATEGY) -> dict:
    """Per-cycle wall times [ms] of step (total and plant) over all repeats."""
    timer = _PlantTimer(ecu_module.simulate_batch)
    ecu_module.simulate_batch = timer
    try:
        total_ms, plant_ms, cpu_ms, repeat_medians = [], [], [], []
        for _ in range(repeats):
            first = len(total_ms)
            ecu = Ecu(seed=seed, strategy=strategy)
            for _ in range(warmup):
                ecu.step()
            for _ in range(cycles):
                timer.s = 0.0
                c0, t0 = time.process_time(), time.perf_counter()
                ecu.step()
                t1, c1 = time.perf_counter(), time.process_time()
                total_ms.append(1e3 * (t1 - t0))
                plant_ms.append(1e3 * timer.s)
                cpu_ms.append(1e3 * (c1 - c0))
            repeat_medians.append(statistics.median(total_ms[first:]))
        n_cyl = ecu.n_cylinders
    finally:
        ecu_module.simulate_batch = timer.inner
    ctrl_ms = [t - p for t, p in zip(total_ms, plant_ms)]

    def stats(values: list[float], per: int = 1) -> dict:
        return {"median": statistics.median(values) / per, "p90": _percentile(values, 90) / per}

    per_cyl = stats(total_ms, n_cyl)
    # The target is judged on the median over the repeats of each repeat's
    # median: an episode in which the host takes the CPU away (steal time,
    # seen here at up to 6 % of a run) then moves a minority of repeats,
    # not the verdict.
    per_cyl["median_of_repeats"] = statistics.median(repeat_medians) / n_cyl
    per_cyl["repeat_medians"] = [m / n_cyl for m in repeat_medians]
    return {
        "scenario": f"Ecu(seed={seed}, strategy={strategy!r}) default: 3000 rpm, closed loop "
                    "2-D, noise and scatter",
        "strategy": strategy,
        "n_cylinders": n_cyl, "cycles": cycles, "warmup": warmup, "repeats": repeats,
        "ms_per_cycle": stats(total_ms), "ms_per_cylinder_cycle": per_cyl,
        "plant_ms_per_cycle": stats(plant_ms), "controller_ms_per_cycle": stats(ctrl_ms),
        "cpu_ms_per_cycle": stats(cpu_ms),
        "target_ms_per_cylinder_cycle": TARGET_MS_PER_CYLINDER_CYCLE,
        "meets_target": per_cyl["median_of_repeats"] <= TARGET_MS_PER_CYLINDER_CYCLE,
        "numba_threads": numba.get_num_threads(),
        "load_average_1min": os.getloadavg()[0], "cpu_count": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
    }


def _print(res: dict) -> None:
    t = Table(title=f"Ecu.step ({res['strategy']}), {res['cycles']} cycles x {res['repeats']} after "
                    f"{res['warmup']} warm-up ({res['numba_threads']} numba threads, "
                    f"load {res['load_average_1min']:.1f} on {res['cpu_count']} CPUs)")
    for col in ("", "median [ms]", "p90 [ms]"):
        t.add_column(col, justify="right")
    for label, key in (("per four-cylinder cycle", "ms_per_cycle"),
                       ("per cylinder-cycle", "ms_per_cylinder_cycle"),
                       ("  plant (simulate_batch) per cycle", "plant_ms_per_cycle"),
                       ("  controller per cycle", "controller_ms_per_cycle"),
                       ("CPU time per cycle (all threads)", "cpu_ms_per_cycle")):
        t.add_row(label, f"{res[key]['median']:.3f}", f"{res[key]['p90']:.3f}")
    Console().print(t)
    verdict = "meets" if res["meets_target"] else "misses"
    per = res["ms_per_cylinder_cycle"]
    print("per-repeat medians [ms per cylinder-cycle]: " +
          ", ".join(f"{m:.3f}" for m in per["repeat_medians"]))
    print(f"median of the repeats {per['median_of_repeats']:.3f} ms per cylinder-cycle "
          f"{verdict} the target of {res['target_ms_per_cylinder_cycle']} ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None,
                    help="numba threads for the plant (default: numba's, all cores)")
    ap.add_argument("--strategy", choices=list(STRATEGIES), default=DEFAULT_STRATEGY,
                    help=f"search strategy of every optimiser (default {DEFAULT_STRATEGY})")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if args.cycles < 1 or args.warmup < 1 or args.repeats < 1:
        print("bench_step: --cycles, --warmup and --repeats must be >= 1", file=sys.stderr)
        return 2
    if args.threads is not None:
        if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
            print(f"bench_step: --threads must be in 1..{numba.config.NUMBA_NUM_THREADS}",
                  file=sys.stderr)
            return 2
        numba.set_num_threads(args.threads)
    res = measure(args.cycles, args.warmup, args.repeats, args.seed, args.strategy)
    res["command"] = " ".join(["scripts/bench_step.py", *(argv if argv is not None
                                                         else sys.argv[1:])])
    _print(res)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
