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
   preload moves that cliff over it; the ensemble mean's minimum therefore
   lies off the edge by as much as the scatter needs, and the table starts
   every cylinder inside the basin (scripts/bench_control.py: each scattered
   cylinder starts within 1.0-1.6x of its own best energy at 12 and 13.5 V,
   1-5x at 10 V). Coil-resistance scatter needs no ensemble: the Eq. 14
   observer reads a high-resistance coil as a hotter one, and the table's
   temperature axis then gives the right pattern.
4. ``robust=True`` (not the default) takes instead, at each grid point, the
   worst ensemble-mean W within +-20 us (coarse) / +-10 us (fine): a start
   far from every cliff, but 5-25x above the cylinders' best energies,
   which cost the optimiser 10-40 cycles after every operating-point change.

Each candidate is one event (opening candidates without a closing brake and
vice versa), all through ``simulate_batch`` (both cores). Every function
takes the plant's ``effects`` (the measured-data loop calibrates a table on
a model with the effects it identified) and, for :func:`search`, a rail
pressure ``ripple`` to average over (the "best achievable" energy of a
cylinder on a running engine, whose rail pressure varies from cycle to
cycle, is the minimum of the EXPECTED energy, not of the ripple-free one).

Used by ``scripts/calibrate_lut.py`` (the command line that writes the
shipped table), ``scripts/bench_control.py`` (best achievable energies) and
``bench_tool.identify.lut`` (a table from an identified model).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..plant import (DrivePattern, Effect, InjectorParameters, OperatingPoint, default_injector,
                     simulate_batch)
from .channel import BaseTable
from .lookup_table import LookupTable, LUTGrid, parameter_hash
from .observer import motion_onset

#: No ripple: the energy at the nominal rail pressure only.
NO_RIPPLE: tuple[tuple[float, float], ...] = ((0.0, 1.0),)


def ripple_quadrature(rel_rms: float, n: int = 3) -> tuple[tuple[float, float], ...]:
    """``n``-point Gauss-Hermite rule for a normal rail-pressure ripple of
    relative RMS ``rel_rms``: (relative deviation, weight) pairs; the
    expected energy E[W(p (1 + e))] is exact for W a polynomial of degree
    up to 2n - 1 in e. The default three points (+-sqrt(3) RMS, weights 1/6,
    2/3, 1/6) are the calibration's; near a brake's cliff W grows by 100x
    within 1 % of pressure, where three points understate the expectation by
    up to a quarter and seven agree with a 201-point rule within about 1 %
    (``studies.metrics``)."""
    if rel_rms <= 0:
        return NO_RIPPLE
    if n == 3:
        a = math.sqrt(3.0) * rel_rms
        return ((-a, 1.0 / 6.0), (0.0, 2.0 / 3.0), (a, 1.0 / 6.0))
    x, w = np.polynomial.hermite_e.hermegauss(int(n))
    w = w / w.sum()
    return tuple((float(xi * rel_rms), float(wi)) for xi, wi in zip(x, w))

#: Default grid: 5 x 5 x 7 nodes over 10-16 V, 6-11 bar and -20..160 degC
#: (~6 min on 2 cores). The temperature axis is the Eq. 14 estimate, which
#: reads a coil with +-10 % resistance scatter as +-30 K hotter or colder, so
#: it spans the physical 0-120 degC plus that. Near 10 V the optimum moves
#: fast with pressure and temperature (the opening force barely exceeds the
#: preload and gas force): with the earlier 4 x 3 x 5 nodes the table at
#: 10 V / 9.3 bar / 85 degC was 40 us and 65 us away from the search's own
#: value there, which left a high-resistance cylinder's optimiser 8 line
#: minimisations short of its optimum (scripts/bench_control.py, issue 3).
DEFAULT_GRID = LUTGrid(u_supply_V=(10.0, 11.0, 12.0, 14.0, 16.0),
                       p_gas_bar=(6.0, 7.25, 8.5, 9.75, 11.0),
                       coil_temp_C=(-20.0, 10.0, 40.0, 70.0, 100.0, 130.0, 160.0))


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
             pattern: DrivePattern, effects: Sequence[Effect] = ()) -> list[NoBrake]:
    """Events without brake pulses: motion onsets (the controller's own
    definition, :func:`motion_onset`) and energies, per (params, op) pair."""
    traces = simulate_batch(params_list, ops, pattern, effects=tuple(effects))
    out = []
    for tr in traces:
        on = motion_onset(tr.t_s, tr.lift_m, tr.stroke_m, tr.t_off_s)
        out.append(NoBrake(on.lift_off_s if on.lift_off_s is not None else math.nan,
                           on.release_s if on.release_s is not None else math.nan,
                           tr.bouncing_energy("pole"), tr.bouncing_energy("seat")))
    return out


def _coarse_candidates(space: SearchSpace) -> tuple[np.ndarray, np.ndarray]:
    """Coarse candidate lists (N, 2) of (position after onset, width) [s]."""
    step = space.coarse_s
    o = np.array([(a, b) for a in _axis(*space.open_after_onset_s, step)
                  for b in _axis(*space.open_tb_s, step)])
    c = np.array([(a, b) for a in _axis(*space.close_after_onset_s, step)
                  for b in _axis(*space.close_tb_s, step)])
    return o, c


def _members(ensemble: Sequence[InjectorParameters], op: OperatingPoint,
             ripple: Sequence[tuple[float, float]]
             ) -> tuple[list[InjectorParameters], list[OperatingPoint], np.ndarray]:
    """Every (injector, rail pressure) pair of an ensemble and a ripple rule,
    with its weight (ensemble members equally weighted, weights sum to 1)."""
    params, ops, weights = [], [], []
    for p in ensemble:
        for eps, share in ripple:
            params.append(p)
            ops.append(dataclasses.replace(op, p_gas_bar=op.p_gas_bar * (1.0 + eps)))
            weights.append(share / len(ensemble))
    w = np.asarray(weights, float)
    return params, ops, w / w.sum()


def evaluate_candidates(ensemble: list[InjectorParameters], op: OperatingPoint,
                        opening: np.ndarray, closing: np.ndarray, pattern: DrivePattern,
                        onsets: list[NoBrake] | None = None, effects: Sequence[Effect] = (),
                        ripple: Sequence[tuple[float, float]] = NO_RIPPLE
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Mean (over the ensemble and the ripple rule) W_open of each opening
    candidate (no closing brake) and W_close of each closing candidate (no
    opening brake) [-].

    Candidates are ``(t_p, t_b)`` [s]; with ``onsets`` (one per member of
    :func:`_members`, in its order) ``t_p`` is taken after that member's own
    motion onset (as the controller does with its observed onset), else
    absolute. Infeasible patterns (brake past the main pulse or the record)
    count as no brake. Not paired in one event: an opening brake that keeps
    the needle from opening at all would give its partner a closing energy
    of 0.
    """
    n_o, n_c = len(opening), len(closing)
    n = n_o + n_c
    if n == 0:
        return np.zeros(0), np.zeros(0)
    m_params, m_ops, m_w = _members(ensemble, op, ripple)
    params_list, ops, pats = [], [], []
    for m, (p, mop) in enumerate(zip(m_params, m_ops)):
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
        ops += [mop] * n
    stops = ["pole" if k % n < n_o else "seat" for k in range(len(pats))]
    w = _energies(params_list, ops, pats, stops, tuple(effects)).reshape(len(m_params), n)
    w = m_w @ w
    return w[:n_o], w[n_o:]


#: Events simulated per ``simulate_batch`` call in :func:`_energies`: a
#: search asks for thousands of events (each a 40 kB trace at 100 kHz); in
#: chunks of this size the traces stay in the cache and are freed at once,
#: instead of some 100 MB allocated, page-faulted in and written per call
#: (which also made two worker processes on one machine slow each other).
ENERGY_CHUNK = 32


def _energies(params_list: list[InjectorParameters], ops: list[OperatingPoint],
              pats: list[DrivePattern], stops: list[str], effects: tuple[Effect, ...]
              ) -> np.ndarray:
    """Eq. 15 energy at ``stops[k]`` of each event k, simulated in chunks
    of :data:`ENERGY_CHUNK` (each event is independent: the same numbers as
    one batch)."""
    w = np.empty(len(pats))
    for a in range(0, len(pats), ENERGY_CHUNK):
        b = a + ENERGY_CHUNK
        traces = simulate_batch(params_list[a:b], ops[a:b], pats[a:b], effects=effects)
        for k, tr in enumerate(traces, start=a):
            w[k] = tr.bouncing_energy(stops[k])
    return w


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


def _around(centre: np.ndarray, half_s: float, step_s: float) -> np.ndarray:
    """A square grid (N, 2) of ``step_s`` within +-``half_s`` of ``centre``
    (no negative position or width)."""
    d = _axis(-half_s, half_s, step_s)
    pts = np.array([(centre[0] + a, centre[1] + b) for a in d for b in d])
    return pts[np.all(pts >= 0, axis=1)]


def _robust_pick(cand: np.ndarray, w: np.ndarray, centre: np.ndarray,
                 space: SearchSpace) -> tuple[np.ndarray, float]:
    """The fine candidate whose worst W within ``robust_fine_s`` is lowest,
    among those inside the fine window proper (all their neighbours were
    evaluated); returns it and its own W."""
    worst = _grid_max_filter(cand, w, space.robust_fine_s)
    inner = np.max(np.abs(cand - centre), axis=1) <= space.fine_half_s + 1e-9
    k = int(np.argmin(np.where(inner, worst, np.inf)))
    return cand[k], float(w[k])


def search(ensemble: list[InjectorParameters], op: OperatingPoint,
           pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
           relative: bool = True, robust: bool = True, effects: Sequence[Effect] = (),
           ripple: Sequence[tuple[float, float]] = NO_RIPPLE) -> tuple[StopResult, StopResult]:
    """Best opening and closing brake at one operating point for an ensemble.

    Coarse grid, then a fine grid around the best coarse point. With
    ``robust`` the objective at a grid point is the worst ensemble-mean W
    within ``robust_coarse_s`` (coarse) / ``robust_fine_s`` (fine) of it: the
    table must be good where the interpolated, observed and scattered
    optimum really lies, not only at the knife edge next to the cliff. With
    ``relative`` the positions are after each member's motion onset (the
    table's coordinates), else absolute (from the nominal member's onset
    window); ``robust=False`` gives the plain minimum (the "best
    achievable" of one cylinder), refined on a 1 us grid. Energies are the
    expectation over ``ripple`` (see :func:`ripple_quadrature`) and the
    ensemble, with the plant ``effects``."""
    m_params, m_ops, m_w = _members(ensemble, op, ripple)
    nb = no_brake(m_params, m_ops, pattern, effects)

    def evaluate(opening: np.ndarray, closing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return evaluate_candidates(ensemble, op, opening, closing, pattern,
                                   nb if relative else None, effects, ripple)

    co, cc = _coarse_candidates(space)
    if not relative:
        k0 = min(range(len(ripple)), key=lambda k: abs(ripple[k][0]))   # nominal pressure
        co = co + [nb[k0].lift_off_s, 0.0]
        cc = cc + [nb[k0].release_s, 0.0]
    wo, wc = evaluate(co, cc)
    r_coarse = space.robust_coarse_s if robust else 0.0
    best_o = co[int(np.argmin(_grid_max_filter(co, wo, r_coarse)))]
    best_c = cc[int(np.argmin(_grid_max_filter(cc, wc, r_coarse)))]
    fine_half = space.fine_half_s + space.robust_fine_s
    fo, fc = _around(best_o, fine_half, space.fine_s), _around(best_c, fine_half, space.fine_s)
    wfo, wfc = evaluate(fo, fc)
    if robust:
        po, w_o = _robust_pick(fo, wfo, best_o, space)
        pc, w_c = _robust_pick(fc, wfc, best_c, space)
    else:
        all_o, all_wo = np.vstack([co, fo]), np.concatenate([wo, wfo])
        all_c, all_wc = np.vstack([cc, fc]), np.concatenate([wc, wfc])
        if space.refine_s > 0:
            # Local refine: a 1 us grid around the best point (the plain
            # minimum sits at a cliff edge, so the last us matter).
            ro = _around(all_o[int(np.argmin(all_wo))], space.refine_half_s, space.refine_s)
            rc = _around(all_c[int(np.argmin(all_wc))], space.refine_half_s, space.refine_s)
            wro, wrc = evaluate(ro, rc)
            all_o, all_wo = np.vstack([all_o, ro]), np.concatenate([all_wo, wro])
            all_c, all_wc = np.vstack([all_c, rc]), np.concatenate([all_wc, wrc])
        ko, kc = int(np.argmin(all_wo)), int(np.argmin(all_wc))
        po, pc, w_o, w_c = all_o[ko], all_c[kc], float(all_wo[ko]), float(all_wc[kc])
    w0_o = float(m_w @ np.array([x.w_open for x in nb]))
    w0_c = float(m_w @ np.array([x.w_close for x in nb]))
    return (StopResult(float(po[0]), float(po[1]), w_o, w0_o),
            StopResult(float(pc[0]), float(pc[1]), w_c, w0_c))


@dataclass(frozen=True)
class NodeTask:
    """One grid node of :func:`calibrate` as a self-contained task (what a
    study engine ships to a worker): the node's index and operating point,
    the injector and its preload ensemble, and the search settings."""

    index: tuple[int, int, int]
    op: OperatingPoint
    params: InjectorParameters
    ensemble: tuple[InjectorParameters, ...]
    pattern: DrivePattern
    space: SearchSpace
    effects: tuple[Effect, ...]
    robust: bool
    useful_cut: float


@dataclass(frozen=True)
class NodeResult:
    """The search result of one node: the opening and closing optimum, the
    nominal injector's motion onsets there [s] (0 where not seen) and
    whether the node is feasible (see :func:`calibrate`)."""

    index: tuple[int, int, int]
    op: OperatingPoint
    opening: StopResult
    closing: StopResult
    lift_off_s: float
    release_s: float
    feasible: bool


def calibration_tasks(grid: LUTGrid = DEFAULT_GRID, params: InjectorParameters | None = None,
                      pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
                      preload_rel: float = 0.05, useful_cut: float = 0.2,
                      effects: Sequence[Effect] = (), robust: bool = False) -> list[NodeTask]:
    """One :class:`NodeTask` per node of ``grid``, in C order of the axes
    (supply, pressure, temperature)."""
    params = params or default_injector()
    ensemble = tuple(preload_ensemble(params, preload_rel))
    U, P, T = grid.axes
    return [NodeTask((i, j, k), OperatingPoint(float(u), float(p), float(temp)), params, ensemble,
                     pattern, space, tuple(effects), robust, useful_cut)
            for i, u in enumerate(U) for j, p in enumerate(P) for k, temp in enumerate(T)]


def calibrate_node(task: NodeTask) -> NodeResult:
    """The search at one node (a pure function of ``task``)."""
    op = task.op
    nb = no_brake([task.params], [op], task.pattern, task.effects)[0]
    ro, rc = search(list(task.ensemble), op, task.pattern, task.space, effects=task.effects,
                    robust=task.robust)
    # A needle that does not reach the pole before the energy window's
    # deadline even without a brake has no meaningful optimum (W ~ 0.1
    # whatever the brake); nor has a node where the valve barely opens and
    # no opening brake cuts W by more than ``useful_cut`` (10 V, hot coil,
    # high pressure: the search then returns an arbitrary short brake, e.g.
    # t_b = 0-60 us, and interpolation drags the neighbouring operating
    # points' values toward it).
    feasible = (math.isfinite(nb.lift_off_s) and math.isfinite(nb.release_s) and
                nb.w_open < 0.05 and ro.w < task.useful_cut * ro.w_no_brake)
    return NodeResult(task.index, op, ro, rc,
                      nb.lift_off_s if math.isfinite(nb.lift_off_s) else 0.0,
                      nb.release_s if math.isfinite(nb.release_s) else 0.0, bool(feasible))


def describe_node(r: NodeResult) -> str:
    """One line of a node's result (the calibration log)."""
    op, ro, rc = r.op, r.opening, r.closing
    return (f"  {op.u_supply_V:5.1f} V {op.p_gas_bar:5.2f} bar {op.coil_temp_C:6.1f} C: open onset+"
            f"{ro.t_p_s * 1e6:4.0f} t_b {ro.t_b_s * 1e6:4.0f} us W {ro.w:.1e}"
            f" (no brake {ro.w_no_brake:.1e}) | close onset+{rc.t_p_s * 1e6:4.0f}"
            f" t_b {rc.t_b_s * 1e6:4.0f} us W {rc.w:.1e} (no brake {rc.w_no_brake:.1e})")


def assemble_table(grid: LUTGrid, results: Sequence[NodeResult],
                   params: InjectorParameters | None = None,
                   pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
                   preload_rel: float = 0.05, verbose: bool = True,
                   effects: Sequence[Effect] = ()) -> BaseTable:
    """The base-value table from every node's :class:`NodeResult` (any
    order), infeasible nodes extrapolated (:func:`_fill_infeasible`)."""
    params = params or default_injector()
    values = np.zeros(grid.shape + (2, 2))
    onsets = np.zeros(grid.shape + (2, 2))
    feasible = np.ones(grid.shape, bool)
    seen = np.zeros(grid.shape, bool)
    for r in results:
        values[r.index + (0,)] = (r.opening.t_p_s, r.opening.t_b_s)
        values[r.index + (1,)] = (r.closing.t_p_s, r.closing.t_b_s)
        onsets[r.index + (0, 0)] = r.lift_off_s
        onsets[r.index + (1, 0)] = r.release_s
        feasible[r.index] = r.feasible
        seen[r.index] = True
    if not seen.all():
        raise ValueError(f"assemble_table: {int((~seen).sum())} node(s) of the grid have no result")
    n_fill = _fill_infeasible(values, onsets, feasible, grid.axes[2])
    if verbose and n_fill:
        print(f"  {n_fill} node(s) where the valve does not open in time or no brake helps: "
              "extrapolated along the temperature axis from the feasible nodes below")
    extra = (f" with effects {', '.join(f'{e.name}={e.strength:g}' for e in effects)}"
             if effects else "")
    source = (f"ecu_emulator/controller/calibration.py: offline search (coarse {space.coarse_s * 1e6:.0f} us, "
              f"fine {space.fine_s * 1e6:.0f} us) of the mean Eq. 15 energy over default_injector "
              f"and its +-{preload_rel * 100:.0f} % spring-preload corners, t_inj "
              f"{pattern.t_inj_s * 1e3:.2f} ms; t_p after the motion onset{extra}")
    h = parameter_hash(params)
    return BaseTable(LookupTable(grid, values, source=source, plant_hash=h),
                     LookupTable(grid, onsets, source="ecu_emulator/controller/calibration.py: motion onsets "
                                 "of default_injector without brake pulses (t_p fields; "
                                 "lift-off after switch-on, release after switch-off)",
                                 plant_hash=h, learning_rate=1.0, max_deviation_s=None))


#: The onset table's grid: the brake table's, with the supply axis every
#: 0.5 V up to 14 V. The lift-off moves like 1/(U - U_pull-in) (1.58 ms at
#: 10 V, 1.03 ms at 13.5 V); interpolated over 12-14 V it came out 9.6 us
#: late at 13.5 V (mean over 24 injectors of the scatter), which a
#: reinitialisation carried to 10 V twice over (scripts/bench_control.py,
#: seed 0: first events at 10 V braked 10-30 us early). 0.5 V leaves < 2 us.
ONSET_GRID = LUTGrid(u_supply_V=(10.0, 10.5, 11.0, 11.5, 12.0, 12.5, 13.0, 13.5, 14.0, 15.0, 16.0),
                     p_gas_bar=DEFAULT_GRID.p_gas_bar, coil_temp_C=DEFAULT_GRID.coil_temp_C)


def onset_table(grid: LUTGrid = ONSET_GRID, params: InjectorParameters | None = None,
                pattern: DrivePattern = DrivePattern(), effects: Sequence[Effect] = (),
                base: LookupTable | None = None) -> LookupTable:
    """The nominal onsets (:class:`BaseTable`'s ``onsets``) on ``grid``: one
    event without brakes per node; a node where the needle does not lift
    or release in the record is extrapolated along the temperature axis
    from the nodes below (:func:`_fill_infeasible`). With ``base`` (an
    onset table on a coarser supply axis, e.g. the one :func:`calibrate`
    wrote): where ``base`` differs from the plant at a node of its own (a
    corner it extrapolated with its brake table), every node of ``grid``
    within that cell keeps ``base``'s interpolated value, so the onsets
    stay consistent with the brake table there."""
    params = params or default_injector()
    ops = [OperatingPoint(u, p, t) for u in grid.u_supply_V for p in grid.p_gas_bar
           for t in grid.coil_temp_C]
    res = no_brake([params] * len(ops), ops, pattern, effects)
    onsets = np.zeros(grid.shape + (2, 2))
    onsets[..., 0, 0] = np.reshape([r.lift_off_s for r in res], grid.shape)
    onsets[..., 1, 0] = np.reshape([r.release_s for r in res], grid.shape)
    feasible = np.all(np.isfinite(onsets[..., :, 0]), axis=-1)
    onsets[~feasible] = 0.0
    _fill_infeasible(np.zeros_like(onsets), onsets, feasible, grid.axes[2])
    if base is not None:
        _keep_base_corners(grid, onsets, base)
    return LookupTable(grid, onsets, source="ecu_emulator/controller/calibration.py: motion onsets "
                       "of default_injector without brake pulses (t_p fields; lift-off after "
                       "switch-on, release after switch-off), onset_table on ONSET_GRID",
                       plant_hash=parameter_hash(params), learning_rate=1.0,
                       max_deviation_s=None)


def _keep_base_corners(grid: LUTGrid, onsets: np.ndarray, base: LookupTable) -> None:
    """See :func:`onset_table` (``base``); in place."""
    bu = np.asarray(base.grid.u_supply_V)
    for i, u in enumerate(grid.u_supply_V):
        k = int(np.clip(np.searchsorted(bu, u), 1, bu.size - 1))
        cell = {float(bu[k - 1]), float(bu[k])} if u not in bu else {float(u)}
        for j, p in enumerate(grid.p_gas_bar):
            for m, t in enumerate(grid.coil_temp_C):
                for s, stop in enumerate(("opening", "closing")):
                    differs = any(abs(base.lookup(uc, p, t, stop)[0] - _node(grid, onsets, uc, j, m, s))
                                  > 1e-9 for uc in cell)
                    if differs:
                        onsets[i, j, m, s, 0] = base.lookup(u, p, t, stop)[0]


def _node(grid: LUTGrid, onsets: np.ndarray, u: float, j: int, m: int, s: int) -> float:
    """The plant's onset at supply node ``u`` of ``grid`` (a node of both grids)."""
    return float(onsets[list(grid.u_supply_V).index(u), j, m, s, 0])


def calibrate(grid: LUTGrid = DEFAULT_GRID, params: InjectorParameters | None = None,
              pattern: DrivePattern = DrivePattern(), space: SearchSpace = SearchSpace(),
              preload_rel: float = 0.05, useful_cut: float = 0.2,
              verbose: bool = True, effects: Sequence[Effect] = (),
              robust: bool = False) -> BaseTable:
    """The base-value table: :func:`search` (relative to the motion onsets)
    at every node of ``grid``, plus the nominal onsets there, serially in
    this process (:func:`calibrate_node` per node, :func:`assemble_table`;
    a study engine runs the same nodes elsewhere). Nodes where the valve
    does not open in time, or where the best opening brake keeps more than
    ``useful_cut`` of the no-brake energy, are extrapolated along the
    temperature axis (:func:`_fill_infeasible`). ``effects``: the plant
    effects of the model the table is calibrated on; ``robust``: see the
    module docstring (step 4)."""
    params = params or default_injector()
    tasks = calibration_tasks(grid, params, pattern, space, preload_rel, useful_cut, effects,
                              robust)
    t0 = time.perf_counter()
    results = []
    for task in tasks:
        results.append(calibrate_node(task))
        if verbose:
            print(f"{describe_node(results[-1])}  [{time.perf_counter() - t0:5.1f} s]", flush=True)
    return assemble_table(grid, results, params, pattern, space, preload_rel, verbose, effects)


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
