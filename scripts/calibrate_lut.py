#!/usr/bin/env python3
"""Offline calibration of the base-value look-up table (paper section 4.3).

At each node (supply voltage, gas pressure, coil temperature) of a small
grid, a search on the plant model finds the brake pulses ``[t_p, t_b]`` of
both stops; the result is the shipped table ``ecu_emulator/data/base_lut.json``
that the controller interpolates at run time (Eqs. 17-18: the table's base
values lead the optimiser into the convex neighbourhood of the minimum).

The search, per node and stop:

1. a coarse grid (20 us) over a window placed relative to the no-brake
   impact time of that node (so the same window fits 10 V and 16 V);
2. a fine grid (5 us) around the best coarse point;
3. the objective is the MEAN bouncing energy (Eq. 15) over a small
   ensemble of injectors: the nominal one and the spring-preload scatter
   corners (+-5 %). The nominal minimum lies next to a cliff (a brake a few
   us too late lets the needle hit at full speed), and 5 % more or less
   preload moves that cliff over it; the table must start every cylinder
   inside the basin, the optimiser then finds each cylinder's own minimum.
   Coil-resistance scatter needs no ensemble: the Eq. 14 observer reads a
   high-resistance coil as a hotter one, and the table's temperature axis
   then gives the right pattern.

Each candidate is one event (opening candidates without a closing brake and
vice versa), all through ``simulate_batch`` (both cores).

Usage: ``scripts/calibrate_lut.py [--out PATH] [--grid U P T] [--quick]``.
The functions here are also used by ``scripts/bench_control.py`` for the
"best achievable" energy of each cylinder.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ecu_emulator.controller.channel import BaseTable
from ecu_emulator.controller.lookup_table import LookupTable, LUTGrid, parameter_hash
from ecu_emulator.controller.observer import motion_onset
from ecu_emulator.plant import (DrivePattern, InjectorParameters, OperatingPoint,
                                default_injector, simulate_batch)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "ecu_emulator" / "data" / "base_lut.json"

#: Default grid: 4 x 3 x 5 nodes over 10-16 V, 6-11 bar and -20..160 degC
#: (~4 min on 2 cores). The temperature axis is the Eq. 14 estimate, which
#: reads a coil with +-10 % resistance scatter as +-30 K hotter or colder, so
#: it spans the physical 0-120 degC plus that. With 3 x 3 x 3 nodes (~1.2
#: min, ``--grid 3 3 3``) the interpolated opening brake is up to 7x worse
#: than at the node optima between 60 and 120 degC; with 4 voltage and 4-5
#: temperature nodes every test point stays within 2x.
DEFAULT_GRID = LUTGrid(u_supply_V=(10.0, 12.0, 14.0, 16.0), p_gas_bar=(6.0, 8.5, 11.0),
                       coil_temp_C=(-20.0, 25.0, 70.0, 115.0, 160.0))


@dataclass(frozen=True)
class NoBrake:
    """One event without brake pulses: motion onsets [s] (NaN when not seen)
    and energies (Eq. 15)."""

    lift_off_s: float
    release_s: float
    w_open: float
    w_close: float


@dataclass(frozen=True)
class SearchSpace:
    """Where and how finely to search, relative to the motion onsets
    (assumptions from the landscapes of the default injector: the opening
    optimum lies ~0.25 ms after lift-off with a 0.15-0.4 ms brake, the
    closing one ~0.17 ms after the release with 0.35-0.6 ms).

    All times in s. ``coarse_s``/``fine_s``: grid steps; ``fine_half_s``:
    half-width of the fine grid around the best coarse point;
    ``robust_coarse_s``/``robust_fine_s``: the robust objective's radius
    (see :func:`search`): +-20 us on the coarse grid finds the widest basin,
    +-10 us on the fine grid keeps the chosen point 10 us from the cliff
    (trilinear interpolation between nodes is off by ~10 us);
    ``refine_s``/``refine_half_s``: the last, 1 us grid of a plain
    (non-robust) search.
    """

    open_after_onset_s: tuple[float, float] = (0.0, 0.50e-3)
    open_tb_s: tuple[float, float] = (0.04e-3, 0.56e-3)
    close_after_onset_s: tuple[float, float] = (0.0, 0.60e-3)
    close_tb_s: tuple[float, float] = (0.10e-3, 1.00e-3)
    coarse_s: float = 20e-6
    fine_s: float = 5e-6
    fine_half_s: float = 20e-6
    robust_coarse_s: float = 20e-6
    robust_fine_s: float = 10e-6
    refine_s: float = 1e-6
    refine_half_s: float = 4e-6


@dataclass(frozen=True)
class StopResult:
    """Best pattern of one stop: ``t_p_s``, ``t_b_s`` [s], the objective
    (ensemble mean W, Eq. 15) and the energy without a brake pulse."""

    t_p_s: float
    t_b_s: float
    w: float
    w_no_brake: float


def preload_ensemble(params: InjectorParameters, rel: float = 0.05) -> list[InjectorParameters]:
    """The nominal injector and its spring-preload scatter corners (+-rel)."""
    f0 = params.mechanics.f_preload_N
    return [params] + [params.with_changes(**{"mechanics.f_preload_N": f0 * (1 + s * rel)})
                       for s in (-1.0, 1.0)]


def _axis(lo: float, hi: float, step: float) -> np.ndarray:
    n = int(np.floor((hi - lo) / step + 1e-9)) + 1
    return lo + step * np.arange(n)


def no_brake(params_list: list[InjectorParameters], ops: list[OperatingPoint],
             pattern: DrivePattern) -> list[NoBrake]:
    """Events without brake pulses: motion onsets (the controller's own
    definition, :func:`motion_onset`) and energies, per (params, op) pair."""
    traces = simulate_batch(params_list, ops, pattern)
    out = []
    for tr in traces:
        on = motion_onset(tr.t_s, tr.lift_m, tr.stroke_m, tr.t_off_s)
        out.append(NoBrake(on.lift_off_s if on.lift_off_s is not None else math.nan,
                           on.release_s if on.release_s is not None else math.nan,
                           tr.bouncing_energy("pole"), tr.bouncing_energy("seat")))
    return out


def _relative_candidates(space: SearchSpace, pattern: DrivePattern,
                         step: float) -> tuple[np.ndarray, np.ndarray]:
    """Coarse candidate lists (N, 2) of (position after onset, width) [s]."""
    o = np.array([(a, b) for a in _axis(*space.open_after_onset_s, step)
                  for b in _axis(*space.open_tb_s, step)])
    c = np.array([(a, b) for a in _axis(*space.close_after_onset_s, step)
                  for b in _axis(*space.close_tb_s, step)])
    return o, c


def evaluate_candidates(ensemble: list[InjectorParameters], op: OperatingPoint,
                        opening: np.ndarray, closing: np.ndarray, pattern: DrivePattern,
                        onsets: list[NoBrake] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean (over the ensemble) W_open of each opening candidate (no closing
    brake) and W_close of each closing candidate (no opening brake) [-].

    Candidates are ``(t_p, t_b)`` [s]; with ``onsets`` (one per ensemble
    member) ``t_p`` is taken after that member's own motion onset (as the
    controller does with its observed onset), else absolute. Infeasible
    patterns (brake past the main pulse or the record) count as no brake.
    Not paired in one event: an opening brake that keeps the needle from
    opening at all would give its partner a closing energy of 0.
    """
    n_o, n_c = len(opening), len(closing)
    n = n_o + n_c
    if n == 0:
        return np.zeros(0), np.zeros(0)
    params_list, ops, pats = [], [], []
    for m, p in enumerate(ensemble):
        off_o = onsets[m].lift_off_s if onsets is not None else 0.0
        off_c = onsets[m].release_s if onsets is not None else 0.0
        for a, b in opening:
            tp = a + off_o
            ok = math.isfinite(tp) and tp + b < pattern.t_inj_s - 100e-6
            pats.append(pattern.with_brakes(tp, b, None, None) if ok else pattern)
        for a, b in closing:
            tp = a + off_c
            ok = math.isfinite(tp) and tp + b < pattern.t_record_after_off_s - 100e-6
            pats.append(pattern.with_brakes(None, None, tp, b) if ok else pattern)
        params_list += [p] * n
        ops += [op] * n
    traces = simulate_batch(params_list, ops, pats)
    w = np.array([tr.bouncing_energy("pole") if k % n < n_o else tr.bouncing_energy("seat")
                  for k, tr in enumerate(traces)]).reshape(len(ensemble), n).mean(axis=0)
    return w[:n_o], w[n_o:]


def _grid_max_filter(cand: np.ndarray, w: np.ndarray, radius_s: float) -> np.ndarray:
    """For candidates on a regular grid: the largest W within +-radius_s in
    both coordinates (a robust objective: the worst of the neighbourhood)."""
    if radius_s <= 0:
        return w
    out = np.empty_like(w)
    for k, (a, b) in enumerate(cand):
        near = ((np.abs(cand[:, 0] - a) <= radius_s + 1e-9) &
                (np.abs(cand[:, 1] - b) <= radius_s + 1e-9))
        out[k] = np.max(w[near])
    return out


def _fine(best: np.ndarray, space: SearchSpace) -> np.ndarray:
    half = space.fine_half_s + space.robust_fine_s
    d = _axis(-half, half, space.fine_s)
    pts = np.array([(best[0] + a, best[1] + b) for a in d for b in d])
    return pts[(pts[:, 0] >= 0) & (pts[:, 1] >= 0)]


def search(ensemble: list[InjectorParameters], op: OperatingPoint,
           pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
           relative: bool = True, robust: bool = True) -> tuple[StopResult, StopResult]:
    """Best opening and closing brake at one operating point for an ensemble.

    Coarse grid, then a fine grid around the best coarse point. With
    ``robust`` the objective at a grid point is the worst ensemble-mean W
    within ``robust_coarse_s`` (coarse) / ``robust_fine_s`` (fine) of it: the
    table must be good where the interpolated, observed and scattered
    optimum really lies, not only at the knife edge next to the cliff. With
    ``relative`` the positions are after each member's motion onset (the
    table's coordinates), else absolute (from the nominal member's onset
    window); ``robust=False`` gives the plain minimum (the "best
    achievable" of one cylinder)."""
    nb = no_brake(ensemble, [op] * len(ensemble), pattern)
    co, cc = _relative_candidates(space, pattern, space.coarse_s)
    onsets: list[NoBrake] | None = nb
    if not relative:
        onsets = None
        co = co + [nb[0].lift_off_s, 0.0]
        cc = cc + [nb[0].release_s, 0.0]
    wo, wc = evaluate_candidates(ensemble, op, co, cc, pattern, onsets)
    rc_ = space.robust_coarse_s if robust else 0.0
    rf_ = space.robust_fine_s if robust else 0.0
    jo = int(np.argmin(_grid_max_filter(co, wo, rc_)))
    jc = int(np.argmin(_grid_max_filter(cc, wc, rc_)))
    fo, fc = _fine(co[jo], space), _fine(cc[jc], space)
    wfo, wfc = evaluate_candidates(ensemble, op, fo, fc, pattern, onsets)
    ro_, rcl = _grid_max_filter(fo, wfo, rf_), _grid_max_filter(fc, wfc, rf_)
    # Keep the robust choice inside the fine window proper (its neighbours measured).
    inner_o = np.max(np.abs(fo - co[jo]), axis=1) <= space.fine_half_s + 1e-9
    inner_c = np.max(np.abs(fc - cc[jc]), axis=1) <= space.fine_half_s + 1e-9
    io = int(np.argmin(np.where(inner_o, ro_, np.inf)))
    ic = int(np.argmin(np.where(inner_c, rcl, np.inf)))
    if not robust:
        all_o, all_wo = np.vstack([co, fo]), np.concatenate([wo, wfo])
        all_c, all_wc = np.vstack([cc, fc]), np.concatenate([wc, wfc])
        ko, kc = int(np.argmin(all_wo)), int(np.argmin(all_wc))
        if space.refine_s > 0:
            # Local refine: a 1 us grid around the best point (the plain
            # minimum sits at a cliff edge, so the last us matter).
            d = _axis(-space.refine_half_s, space.refine_half_s, space.refine_s)
            ro_ = np.array([all_o[ko] + (a, b) for a in d for b in d])
            rc2 = np.array([all_c[kc] + (a, b) for a in d for b in d])
            ro_, rc2 = ro_[np.all(ro_ >= 0, axis=1)], rc2[np.all(rc2 >= 0, axis=1)]
            wro, wrc = evaluate_candidates(ensemble, op, ro_, rc2, pattern, onsets)
            all_o, all_wo = np.vstack([all_o, ro_]), np.concatenate([all_wo, wro])
            all_c, all_wc = np.vstack([all_c, rc2]), np.concatenate([all_wc, wrc])
            ko, kc = int(np.argmin(all_wo)), int(np.argmin(all_wc))
        po, pc, w_o, w_c = all_o[ko], all_c[kc], all_wo[ko], all_wc[kc]
    else:
        po, pc, w_o, w_c = fo[io], fc[ic], wfo[io], wfc[ic]
    w0_o = float(np.mean([x.w_open for x in nb]))
    w0_c = float(np.mean([x.w_close for x in nb]))
    return (StopResult(float(po[0]), float(po[1]), float(w_o), w0_o),
            StopResult(float(pc[0]), float(pc[1]), float(w_c), w0_c))


def calibrate(grid: LUTGrid = DEFAULT_GRID, params: InjectorParameters | None = None,
              pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
              preload_rel: float = 0.05, verbose: bool = True) -> BaseTable:
    """The base-value table: :func:`search` (relative to the motion onsets)
    at every node of ``grid``, plus the nominal onsets there."""
    params = params or default_injector()
    ensemble = preload_ensemble(params, preload_rel)
    U, P, T = grid.axes
    values = np.zeros(grid.shape + (2, 2))
    onsets = np.zeros(grid.shape + (2, 2))
    feasible = np.ones(grid.shape, bool)
    t0 = time.perf_counter()
    for i, u in enumerate(U):
        for j, p in enumerate(P):
            for k, temp in enumerate(T):
                op = OperatingPoint(float(u), float(p), float(temp))
                nb = no_brake([params], [op], pattern)[0]
                ro, rc = search(ensemble, op, pattern, space)
                values[i, j, k, 0] = (ro.t_p_s, ro.t_b_s)
                values[i, j, k, 1] = (rc.t_p_s, rc.t_b_s)
                onsets[i, j, k, 0, 0] = nb.lift_off_s if math.isfinite(nb.lift_off_s) else 0.0
                onsets[i, j, k, 1, 0] = nb.release_s if math.isfinite(nb.release_s) else 0.0
                # A needle that does not reach the pole before the energy
                # window's deadline even without a brake has no meaningful
                # optimum (W ~ 0.1 whatever the brake).
                feasible[i, j, k] = (math.isfinite(nb.lift_off_s) and
                                     math.isfinite(nb.release_s) and nb.w_open < 0.05)
                if verbose:
                    print(f"  {u:5.1f} V {p:5.2f} bar {temp:6.1f} C: open onset+"
                          f"{ro.t_p_s * 1e6:4.0f} t_b {ro.t_b_s * 1e6:4.0f} us W {ro.w:.1e}"
                          f" (no brake {ro.w_no_brake:.1e}) | close onset+{rc.t_p_s * 1e6:4.0f}"
                          f" t_b {rc.t_b_s * 1e6:4.0f} us W {rc.w:.1e} (no brake "
                          f"{rc.w_no_brake:.1e})  [{time.perf_counter() - t0:5.1f} s]", flush=True)
    n_fill = _fill_infeasible(values, onsets, feasible, T)
    if verbose and n_fill:
        print(f"  {n_fill} node(s) where the valve does not open in time: extrapolated along "
              "the temperature axis from the feasible nodes below")
    source = (f"scripts/calibrate_lut.py: offline search (coarse {space.coarse_s * 1e6:.0f} us, "
              f"fine {space.fine_s * 1e6:.0f} us) of the mean Eq. 15 energy over default_injector "
              f"and its +-{preload_rel * 100:.0f} % spring-preload corners, t_inj "
              f"{pattern.t_inj_s * 1e3:.2f} ms; t_p after the motion onset")
    h = parameter_hash(params)
    return BaseTable(LookupTable(grid, values, source=source, plant_hash=h),
                     LookupTable(grid, onsets, source="scripts/calibrate_lut.py: motion onsets "
                                 "of default_injector without brake pulses (t_p fields; "
                                 "lift-off after switch-on, release after switch-off)",
                                 plant_hash=h, learning_rate=1.0, max_deviation_s=None))


def _fill_infeasible(values: np.ndarray, onsets: np.ndarray, feasible: np.ndarray,
                     temps: np.ndarray) -> int:
    """Replace infeasible nodes (in place) by linear extrapolation along the
    temperature axis from the two nearest feasible nodes below (a copy of
    one if only one); the table then stays smooth into a corner where the
    valve barely opens (hot coil, low supply, high pressure), which a
    scattered coil's equivalent temperature can reach. Returns the count."""
    n = 0
    for i in range(feasible.shape[0]):
        for j in range(feasible.shape[1]):
            ok = [k for k in range(feasible.shape[2]) if feasible[i, j, k]]
            for k in range(feasible.shape[2]):
                if feasible[i, j, k]:
                    continue
                below = [q for q in ok if q < k][-2:]
                if not below:
                    continue
                n += 1
                for arr in (values, onsets):
                    if len(below) == 1:
                        arr[i, j, k] = arr[i, j, below[0]]
                    else:
                        a, b = below
                        slope = (arr[i, j, b] - arr[i, j, a]) / (temps[b] - temps[a])
                        arr[i, j, k] = np.maximum(arr[i, j, b] + slope * (temps[k] - temps[b]), 0.0)
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help="table file (.json or .npz), default %(default)s")
    ap.add_argument("--grid", type=int, nargs=3, metavar=("NU", "NP", "NT"), default=None,
                    help="nodes per axis over 10-16 V, 6-11 bar, -20..160 degC (default 4 3 5)")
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
    table = calibrate(grid, space=space)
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
