#!/usr/bin/env python3
"""Write the controller's base-value look-up table (paper section 4.3).

The search itself is :mod:`ecu_emulator.controller.calibration` (see its
docstring for the method); this script runs it over the default grid on the
default injector and writes the shipped table
``ecu_emulator/data/base_lut.json`` (and its onset table next to it).

One task per grid node (:func:`calibrate_node`) on the study engine
(:mod:`ecu_emulator.studies.engine`): a LocalCluster of ``--workers``
processes on 127.0.0.1 (default: one per core), ``--workers 0`` serially in
this process, or a running Dask cluster with ``--scheduler ADDRESS``; the
table is the same bit for bit on every path. A node whose task fails is
named and nothing is written (exit 1); after Ctrl-C the finished nodes go
to ``OUT.incomplete.json`` (``"complete": false``) and no table is written
(exit 130).

Usage: ``scripts/calibrate_lut.py [--out PATH] [--grid U P T] [--quick] [--robust]
[--scheduler ADDRESS] [--workers W]``.
Exit codes: 0 written, 1 cannot write or a node failed, 2 usage error,
3 no scheduler at the address, 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from ecu_emulator.controller.calibration import (DEFAULT_GRID, SearchSpace, assemble_table,
                                                 calibrate_node, calibration_tasks, describe_node)
from ecu_emulator.controller.lookup_table import LUTGrid
from ecu_emulator.studies.engine import EngineConfig, EngineError, run_study

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "ecu_emulator" / "data" / "base_lut.json"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help="table file (.json or .npz), default %(default)s")
    ap.add_argument("--grid", type=int, nargs=3, metavar=("NU", "NP", "NT"), default=None,
                    help="nodes per axis over 10-16 V, 6-11 bar, -20..160 degC (default 5 5 7)")
    ap.add_argument("--robust", action="store_true",
                    help="the robust minimum at each node (worst W within +-20/10 us) instead "
                         "of the plain minimum of the preload-ensemble mean")
    ap.add_argument("--quick", action="store_true",
                    help="a coarser search (40/10 us) on 2 x 2 x 2 nodes unless --grid is given "
                         "(a smoke test, not for shipping)")
    ap.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786)")
    ap.add_argument("--workers", type=int, default=None,
                    help="LocalCluster worker processes (default: one per core; 0 = serial)")
    return ap.parse_args(argv)


def _grid(ns: argparse.Namespace) -> LUTGrid:
    if ns.grid is not None:
        return LUTGrid(tuple(np.linspace(10.0, 16.0, ns.grid[0])),
                       tuple(np.linspace(6.0, 11.0, ns.grid[1])),
                       tuple(np.linspace(-20.0, 160.0, ns.grid[2])))
    if ns.quick:
        return LUTGrid((10.0, 16.0), (6.0, 11.0), (-20.0, 160.0))
    return DEFAULT_GRID


def _write_incomplete(out: Path, results) -> Path:
    path = out.with_name(out.stem + ".incomplete.json")
    path.write_text(json.dumps({"complete": False, "nodes": [
        {"index": list(r.index), "op": dataclasses.asdict(r.op),
         "opening": dataclasses.asdict(r.opening), "closing": dataclasses.asdict(r.closing),
         "lift_off_s": r.lift_off_s, "release_s": r.release_s, "feasible": r.feasible}
        for r in results]}, indent=1))
    return path


def main(argv: list[str] | None = None) -> int:
    ns = parse_args(argv)
    if ns.grid is not None and min(ns.grid) < 1:
        print("calibrate_lut: --grid needs at least 1 node per axis", file=sys.stderr)
        return 2
    if ns.out.suffix not in (".json", ".npz"):
        print(f"calibrate_lut: {ns.out}: use a .json or .npz file name", file=sys.stderr)
        return 2
    if ns.workers is not None and (ns.workers < 0 or ns.scheduler is not None):
        print("calibrate_lut: --workers must be >= 0 and does not go with --scheduler",
              file=sys.stderr)
        return 2
    grid = _grid(ns)
    space = SearchSpace(coarse_s=40e-6, fine_s=10e-6) if ns.quick else SearchSpace()
    print(f"calibrating {grid.shape[0]} x {grid.shape[1]} x {grid.shape[2]} nodes ...")
    t0 = time.perf_counter()
    tasks = calibration_tasks(grid, space=space, robust=ns.robust)
    try:
        res = run_study(calibrate_node, tasks, EngineConfig(ns.scheduler, ns.workers), name="node")
    except EngineError as exc:
        print(f"calibrate_lut: {exc}", file=sys.stderr)
        return 3
    print(f"  on {res.engine} in {res.wall_s:.0f} s")
    results = res.values()
    for r in results:
        print(describe_node(r))
    for o in res.failures:
        print(f"calibrate_lut: node {tasks[o.index].index} ({tasks[o.index].op}) failed: "
              f"{o.error}", file=sys.stderr)
    try:
        ns.out.parent.mkdir(parents=True, exist_ok=True)
        if not res.complete:
            path = _write_incomplete(ns.out, results)
            print(f"interrupted: {len(results)} of {len(tasks)} nodes in {path}; no table written")
            return 130
        if res.failures:
            return 1
        table = assemble_table(grid, results, space=space)
        paths = table.save(ns.out)
    except OSError as exc:
        print(f"calibrate_lut: cannot write {ns.out}: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {', '.join(str(p) for p in paths)} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
