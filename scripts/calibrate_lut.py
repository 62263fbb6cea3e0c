#!/usr/bin/env python3
"""Write the controller's base-value look-up table (paper section 4.3).

The search itself is :mod:`ecu_emulator.controller.calibration` (see its
docstring for the method); this script runs it over the default grid on the
default injector and writes the shipped table
``ecu_emulator/data/base_lut.json`` (and its onset table next to it).

Usage: ``scripts/calibrate_lut.py [--out PATH] [--grid U P T] [--quick]``.
Exit codes: 0 written, 1 cannot write, 2 usage error.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ecu_emulator.controller.calibration import DEFAULT_GRID, SearchSpace, calibrate
from ecu_emulator.controller.lookup_table import LUTGrid

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "ecu_emulator" / "data" / "base_lut.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help="table file (.json or .npz), default %(default)s")
    ap.add_argument("--grid", type=int, nargs=3, metavar=("NU", "NP", "NT"), default=None,
                    help="nodes per axis over 10-16 V, 6-11 bar, -20..160 degC (default 5 5 7)")
    ap.add_argument("--robust", action="store_true",
                    help="the robust minimum at each node (worst W within +-20/10 us) instead "
                         "of the plain minimum of the preload-ensemble mean")
    ap.add_argument("--quick", action="store_true",
                    help="2 x 2 x 2 nodes and a coarser search (a smoke test, not for shipping)")
    ns = ap.parse_args(argv)
    grid, space = DEFAULT_GRID, SearchSpace()
    if ns.quick:
        grid = LUTGrid((10.0, 16.0), (6.0, 11.0), (-20.0, 160.0))
        space = SearchSpace(coarse_s=40e-6, fine_s=10e-6)
    elif ns.grid is not None:
        if min(ns.grid) < 1:
            print("calibrate_lut: --grid needs at least 1 node per axis", file=sys.stderr)
            return 2
        grid = LUTGrid(tuple(np.linspace(10.0, 16.0, ns.grid[0])),
                       tuple(np.linspace(6.0, 11.0, ns.grid[1])),
                       tuple(np.linspace(-20.0, 160.0, ns.grid[2])))
    if ns.out.suffix not in (".json", ".npz"):
        print(f"calibrate_lut: {ns.out}: use a .json or .npz file name", file=sys.stderr)
        return 2
    print(f"calibrating {grid.shape[0]} x {grid.shape[1]} x {grid.shape[2]} nodes ...")
    t0 = time.perf_counter()
    table = calibrate(grid, space=space, robust=ns.robust)
    try:
        ns.out.parent.mkdir(parents=True, exist_ok=True)
        paths = table.save(ns.out)
    except OSError as exc:
        print(f"calibrate_lut: cannot write {ns.out}: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {', '.join(str(p) for p in paths)} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
