#!/usr/bin/env python3
"""Benchmark of the closed loop on the emulated ECU (issue 3's measured result).

Runs, with measurement noise, one ECU (seeded scatter, four cylinders, eight
optimisers) through the scenarios, in this order, so the table learns along
the way:

1. ``start``: power-up at the default operating point (12 V, 9.3 bar,
   58.7 degC);
2. ``supply_12_to_13.5V``: the first visit of 13.5 V (60 cycles; the
   optimisers converge there and the table learns);
3. ``supply_13.5_to_10V``: step to 10 V;
4. ``gas_8_to_9.3bar``: settled at 8 bar (12 V), step to 9.3 bar;
5. ``warmup_20_to_100C``: settled at a 20 degC coil, a ramp to 100 degC
   (8 K/s, the set ramp of the thermal model);
6. ``revisit_10_to_13.5V``: back at 58.7 degC and 10 V, a step to 13.5 V
   again, now starting from the table learnt in scenario 2.

For each scenario and each of the eight channels (cylinder x stop):

* measurements (engine cycles) after the change until the true energy
  (Eq. 15) is "within 10 % of the best achievable", ``W <= 1.1 W_best``
  (``cycles_to_converge``); beside it the looser ``W <= 2 W_best`` and
  ``W <= W_best + 0.1 (W_no_brake - W_best)`` (90 % of the achievable
  reduction). ``W_best`` (the oracle, ``studies.metrics.ORACLE_SEARCH``)
  is the minimum, on that cylinder's own plant at the scenario's operating
  point, of the energy expected over the ECU's rail-pressure ripple (0.5 %
  RMS, a seven-point Gauss-Hermite rule): the basin located on 20 / 5 us
  grids at the nominal pressure, a 10 us grid of the expectation around
  it, then Nelder-Mead from its two best points and, after the runs, from
  the settled pattern of the run and of the table alone (the oracle must
  be a lower bound of what any of them holds). ``--oracle grid``: the
  earlier 20 / 5 / 1 us grids of a three-point rule (which understates the
  expectation next to the cliff by up to a quarter).
  rail-pressure ripple (0.5 % RMS). Measurement 1 is the first event at the
  new operating point (the supervisor reads supply and rail pressure just
  before it and reinitialises from the table, so it already fires the new
  point's pattern; a coil temperature change is seen through the Eq. 14
  estimate of an event). For the ramp, the count runs from each supervisor
  reinitialisation, and the median is over all of them.
* the final impact velocity and rebound height (median of the last 5
  cycles), the mean energy over the scenario against no brake pulses
  (offline, same plant and operating point) and against the table alone
  (a second ECU, same seed, in TABLE_ONLY mode, same sequence).

* the oracle check: per channel the settled pattern (median of the last 5
  patterns), its expected energy over W_best (``settled_over_best``,
  noise-free, the oracle's rule) and ``below_best`` (``noise_free``: that
  energy more than 1 % below W_best; ``measured``: the mean of the last 5
  true energies more than two standard errors below, the error from the
  settled pattern's spread over the ripple) and ``best_over_own_pattern``
  (W_best over its own pattern's expected energy on a 15-point rule: an
  oracle that understates what its pattern costs flatters every ratio
  too; ``understated_fraction``: more than 3 % below); per scenario
  ``oracle_resolution_us`` (the final Nelder-Mead simplex, largest over the
  channels), ``settled_over_best`` and ``below_best_fraction``; over all
  of them ``oracle`` (both fractions should be 0). ``final_over_best`` is
  the median of the last 5 true energies over W_best: the typical cycle,
  not the expectation; at the oracle's own pattern it is 0.6-0.9 (most
  cycles miss the cliff that a few hit).
* ``mean_over_best`` per scenario, ``{"opening": x, "closing": y}``: the
  median over the channels of the mean true energy over the scenario
  divided by that channel's ``W_best`` (what the injector pays while the
  controller finds and holds the optimum; 1.0 is the limit). Per channel
  also ``w_over_best``, the energy of every cycle over ``W_best``.

Usage: ``scripts/bench_control.py [--out FILE.json] [--quick] [--seed N]
[--strategy NAME] [--oracle polished|grid] [--refs-cache FILE.json]``
(``NAME`` of ``controller.strategies.STRATEGIES``).
The JSON holds per scenario ``median_cycles_to_converge``,
``energy_reduction_vs_uncontrolled``, ``energy_reduction_vs_table_only``,
``mean_over_best`` (plus the per-channel details).

As a library (``scripts/bench_optimisers.py``): :func:`make_ecus`,
:func:`references`, :func:`run_sequence`, :func:`polish_references`,
:func:`score_all` and :func:`oracle_check`, for any
number of cylinders drawn from the scatter.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ecu_emulator.controller.calibration import SearchSpace
from ecu_emulator.controller.strategies import DEFAULT_STRATEGY, STRATEGIES
from ecu_emulator.ecu import Ecu, EcuConfig, ThermalModel
from ecu_emulator.ecu_types import ControlMode, CycleReport, OperatingPointCommand
from ecu_emulator.plant import OperatingPoint
from ecu_emulator.studies.metrics import (ORACLE_SEARCH, Best, PolishedSearch, best_achievable,
                                          below_best, cycles_until, expected_energy, polish_from)

STOPS = ("opening", "closing")
DEFAULT_OP = OperatingPoint()
#: Ripple rule of the honesty check: W_best against its own pattern's
#: expected energy on this many Gauss-Hermite points (a denser rule than the
#: oracle's seven); more than :data:`UNDERSTATED_REL` below counts as an
#: oracle that understates what its pattern costs.
CHECK_NODES = 15
UNDERSTATED_REL = 0.03
#: ``--oracle`` choices: the polished oracle and the earlier grids.
ORACLES = {"polished": ORACLE_SEARCH, "grid": SearchSpace()}
#: Cycles at the end of a scored phase that make the "settled" state.
SETTLED_CYCLES = 5
#: A settled pattern's expected energy may fall below W_best by this much
#: (relative) without counting as below the oracle: the polish's tolerance
#: on the same seven-point rule.
ORACLE_TOL_REL = 0.01


@dataclass
class Phase:
    """One phase of the sequence: a command, then ``n`` cycles; counted
    phases are scored against ``best_ops`` (coil temperature -> op)."""

    name: str
    command: OperatingPointCommand | None
    n: int
    counted: bool
    best_temps_C: tuple[float, ...] = ()
    u_V: float = DEFAULT_OP.u_supply_V
    p_bar: float = DEFAULT_OP.p_gas_bar
    ramp: bool = False


def phases(quick: bool, n: int | None = None, settle: int | None = None) -> list[Phase]:
    """The scenario sequence (settling phases are not scored). ``n``,
    ``settle``: cycles of each scored step and of each settling phase
    (default 40/60, 25/40 quick); the warm-up ramp keeps its 280 cycles."""
    n_d, settle_d = (25, 40) if quick else (40, 60)
    n = n_d if n is None else int(n)
    settle = settle_d if settle is None else int(settle)
    warm = (20.0, 60.0, 100.0) if quick else tuple(float(t) for t in range(20, 101, 10))
    t0 = DEFAULT_OP.coil_temp_C
    return [
        Phase("start", None, n, True, (t0,), 12.0, 9.3),
        # The first visit of 13.5 V (compared with the revisit at the end).
        Phase("supply_12_to_13.5V", OperatingPointCommand(u_supply_V=13.5), settle, True, (t0,),
              13.5, 9.3),
        Phase("supply_13.5_to_10V", OperatingPointCommand(u_supply_V=10.0), n, True, (t0,),
              10.0, 9.3),
        Phase("settle 8 bar", OperatingPointCommand(u_supply_V=12.0, p_gas_bar=8.0), settle, False),
        Phase("gas_8_to_9.3bar", OperatingPointCommand(p_gas_bar=9.3), n, True, (t0,), 12.0, 9.3),
        Phase("settle 20 C", OperatingPointCommand(T_coil_degC=20.0), 140, False),
        # 80 K at 8 K/s = 10 s = 250 cycles at 25 Hz, then 30 more at 100 degC.
        Phase("warmup_20_to_100C", OperatingPointCommand(T_coil_degC=100.0), 280, True, warm,
              12.0, 9.3, ramp=True),
        Phase("settle 58.7 C, 10 V", OperatingPointCommand(T_coil_degC=t0, u_supply_V=10.0),
              settle + 100, False),
        Phase("revisit_10_to_13.5V", OperatingPointCommand(u_supply_V=13.5), n, True, (t0,),
              13.5, 9.3),
    ]


def offline_references(ecu: Ecu, phase: Phase, space: SearchSpace | PolishedSearch,
                       cylinders: list[int] | None = None) -> dict[int, list[Best]]:
    """Per cylinder (1-based): Best at each of the phase's temperatures.

    The energies are expectations over the ECU's rail-pressure ripple (a
    three-point rule, ``ripple_quadrature``): the cylinder fires at a
    pressure that varies by ``gas_ripple_rel`` from cycle to cycle, so the
    best it can achieve is the minimum of the expected energy. (The
    ripple-free minimum sits on the knife edge of a cliff that a 0.5 %
    ripple moves by about 5 us; no fixed pattern achieves it on average.)"""
    out: dict[int, list[Best]] = {}
    for c in cylinders or range(1, ecu.n_cylinders + 1):
        refs = [best_achievable(ecu.plants[c - 1], OperatingPoint(phase.u_V, phase.p_bar, temp),
                                ecu.drive_pattern(_no_brake()), space, ecu.config.gas_ripple_rel)
                for temp in phase.best_temps_C]
        out[c] = refs
    return out


def _no_brake():
    from ecu_emulator.ecu_types import PulsePatternUs
    return PulsePatternUs(0.0, 0.0, 0.0, 0.0)


def _interp_ref(refs: list[Best], temps: tuple[float, ...], temp: float, stop: str
                ) -> tuple[float, float]:
    """(W_best, W_no_brake) at a coil temperature (log-linear between the
    reference temperatures)."""
    if len(refs) == 1:
        return refs[0].w_best[stop], refs[0].w_no_brake[stop]
    lb = np.interp(temp, temps, [math.log(max(r.w_best[stop], 1e-12)) for r in refs])
    ln = np.interp(temp, temps, [math.log(max(r.w_no_brake[stop], 1e-12)) for r in refs])
    return math.exp(lb), math.exp(ln)


@dataclass
class Record:
    """Per counted phase: per cycle and cylinder, the report fields we score."""

    reports: list[CycleReport] = field(default_factory=list)


def run_sequence(ecu: Ecu, seq: list[Phase], log: bool = True) -> dict[str, Record]:
    """Drive one ECU through the phases; keep the counted phases' reports."""
    out: dict[str, Record] = {}
    for ph in seq:
        if ph.command is not None:
            ecu.set_operating_point(ph.command)
        rec = Record()
        t0 = time.perf_counter()
        for _ in range(ph.n):
            r = ecu.step()
            if ph.counted:
                rec.reports.append(r)
        if ph.counted:
            out[ph.name] = rec
        if log:
            print(f"  [{ecu.mode.name}] {ph.name}: {ph.n} cycles in "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
    return out


def _rows(rec: Record, cylinder: int) -> list:
    return [next(cr for cr in r.cylinders if cr.cylinder == cylinder) for r in rec.reports]


def settled_patterns(rec: Record, cylinder: int) -> dict[str, tuple[float, float]]:
    """Per stop, the pattern a channel holds at the end of a phase: the
    median per coordinate of its last :data:`SETTLED_CYCLES` patterns (a
    probe or a line-search trial among them does not move it) [us]."""
    last = _rows(rec, cylinder)[-SETTLED_CYCLES:]
    po = np.median([(cr.pattern.t_p_o_us, cr.pattern.t_b_o_us) for cr in last], axis=0)
    pc = np.median([(cr.pattern.t_p_c_us, cr.pattern.t_b_c_us) for cr in last], axis=0)
    return {"opening": (float(po[0]), float(po[1])), "closing": (float(pc[0]), float(pc[1]))}


def _settled_op(phase: Phase) -> OperatingPoint:
    """The operating point of a phase's last cycles (the ramp's end)."""
    return OperatingPoint(phase.u_V, phase.p_bar, phase.best_temps_C[-1])


def polish_references(ecu: Ecu, seq: list[Phase], records: list[dict[str, Record]],
                      refs: dict[str, dict[int, list[Best]]],
                      space: PolishedSearch = ORACLE_SEARCH) -> dict[str, dict]:
    """The oracle polished from every strategy's settled pattern (in place:
    the last reference of each phase and cylinder, the phase's final
    operating point); ``records``: the runs of the strategies (and the
    table alone) on ``ecu``'s plants. Returns per phase how many channels
    the polish lowered W_best and by how much at most (relative): what the
    grid and its own Nelder-Mead starts had missed."""
    out = {}
    for ph in seq:
        if not ph.counted:
            continue
        lowered, worst = 0, 0.0
        for c, blist in refs[ph.name].items():
            starts = {s: [settled_patterns(r[ph.name], c)[s] for r in records] for s in STOPS}
            old = blist[-1]
            new = polish_from(ecu.plants[c - 1], _settled_op(ph), ecu.drive_pattern(_no_brake()),
                              old, starts, space, ecu.config.gas_ripple_rel)
            for s in STOPS:
                drop = 1.0 - new.w_best[s] / old.w_best[s]
                if drop > 1e-9:
                    lowered += 1
                    worst = max(worst, drop)
            blist[-1] = new
        out[ph.name] = {"channels_lowered": lowered, "max_drop_rel": worst}
    return out


def settled(ecu: Ecu, phase: Phase, rec: Record, refs: dict[int, list[Best]]) -> dict:
    """Per (cylinder, stop): the settled pattern, its expected energy and
    spread over the ripple (noise-free, the oracle's seven-point rule) and
    the :func:`below_best` checks against the phase's final W_best."""
    out = {}
    op = _settled_op(phase)
    base = ecu.drive_pattern(_no_brake())
    for c in sorted(refs):
        pats = settled_patterns(rec, c)
        rows = _rows(rec, c)[-SETTLED_CYCLES:]
        best = refs[c][-1]
        for stop in STOPS:
            mean, sd = expected_energy(ecu.plants[c - 1], op, base, stop, [pats[stop]],
                                       ecu.config.gas_ripple_rel)
            key = "open" if stop == "opening" else "close"
            w_meas = [getattr(cr, f"w_{key}_true") for cr in rows]
            own = expected_energy(ecu.plants[c - 1], op, base, stop, [best.y_best_us[stop]],
                                  ecu.config.gas_ripple_rel, CHECK_NODES)[0][0]
            out[(c, stop)] = {"settled_pattern_us": pats[stop],
                              "best_over_own_pattern": float(best.w_best[stop] / own),
                              "w_settled_expected": float(mean[0]),
                              "settled_over_best": float(mean[0] / best.w_best[stop]),
                              "oracle_resolution_us": float(best.resolution_us[stop]),
                              "below_best": below_best(best.w_best[stop], float(mean[0]),
                                                       ORACLE_TOL_REL, w_meas, float(sd[0]))}
    return out


def score(phase: Phase, rec: Record, table_rec: Record, refs: dict[int, list[Best]],
          settle: dict | None = None) -> dict:
    """Per-channel and per-scenario numbers of one counted phase."""
    n = len(rec.reports)
    channels = []
    for c in sorted(refs):
        for stop in STOPS:
            rows = [next(cr for cr in r.cylinders if cr.cylinder == c) for r in rec.reports]
            trows = [next(cr for cr in r.cylinders if cr.cylinder == c) for r in table_rec.reports]
            key = "open" if stop == "opening" else "close"
            w = np.array([getattr(cr, f"w_{key}_true") for cr in rows])
            wt = np.array([getattr(cr, f"w_{key}_true") for cr in trows])
            temps = np.array([cr.coil_temp_true_C for cr in rows])
            ref = np.array([_interp_ref(refs[c], phase.best_temps_C, t, stop) for t in temps])
            w_best, w_nb = ref[:, 0], ref[:, 1]
            thr = w_best + 0.1 * (w_nb - w_best)
            if phase.ramp:
                # Each supervisor reinitialisation during the ramp is an
                # operating-point change; its event counts as measurement 1.
                tag = f"cyl{c} reinit:"
                starts = [k for k, r in enumerate(rec.reports)
                          if any(d.startswith(tag) for d in r.decisions)] or [0]
            else:
                starts = [0]
            cyc = cycles_until(w, 1.1 * w_best, starts)
            cyc_90 = cycles_until(w, thr, starts)
            cyc_2x = cycles_until(w, 2.0 * w_best, starts)
            last = rows[-5:]
            v_imp = float(np.median([getattr(cr, f"impact_velocity_{key}_m_s") for cr in last]))
            reb = float(np.median([getattr(cr, f"rebound_{key}_m") for cr in last]))
            channels.append({
                "cylinder": c, "stop": stop,
                "cycles_to_converge": cyc, "cycles_to_90pct_reduction": cyc_90,
                "cycles_to_2_best": cyc_2x, "w_first": float(w[starts[0]]),
                "w_best": float(np.mean(w_best)), "w_no_brake": float(np.mean(w_nb)),
                "w_mean": float(np.mean(w)), "w_table_only_mean": float(np.mean(wt)),
                "w_final_median": float(np.median(w[-5:])),
                "final_over_best": float(np.median(w[-5:]) / np.mean(w_best[-5:])),
                "reduction_vs_no_brake": float(np.mean(w_nb) / np.mean(w)),
                "reduction_vs_table_only": float(np.mean(wt) / np.mean(w)),
                "impact_velocity_m_s": v_imp, "rebound_height_m": reb,
                "within_after_first": _stay_fraction(w, 1.1 * w_best),
                "mean_over_best": float(np.mean(w) / np.mean(w_best)),
                "w_over_best": [round(float(v), 4) for v in w / w_best],
            } | (settle or {}).get((c, stop), {}))
    firsts = [c for ch in channels for c in ch["cycles_to_converge"]]
    never = sum(1 for c in firsts if c is None)
    finite = [c for c in firsts if c is not None]
    # A channel that never converges counts as "more than the phase".
    med = float(np.median([c if c is not None else n + 1 for c in firsts]))
    red = {}
    for stop in STOPS:
        chs = [ch for ch in channels if ch["stop"] == stop]
        red[stop] = float(np.mean([ch["w_no_brake"] for ch in chs]) /
                          np.mean([ch["w_mean"] for ch in chs]))
    red["min_channel"] = float(min(ch["reduction_vs_no_brake"] for ch in channels))
    loose = [c for ch in channels for c in ch["cycles_to_90pct_reduction"]]
    two = [c for ch in channels for c in ch["cycles_to_2_best"]]
    return {"median_cycles_to_converge": med,
            "n_never_converged": never,
            "median_cycles_to_90pct_reduction": float(np.median([c if c is not None else n + 1
                                                                 for c in loose])),
            "median_cycles_to_2_best": float(np.median([c if c is not None else n + 1
                                                        for c in two])),
            "w_first_over_no_brake": {
                stop: float(np.mean([ch["w_first"] / ch["w_no_brake"] for ch in channels
                                     if ch["stop"] == stop])) for stop in STOPS},
            "energy_reduction_vs_uncontrolled": red,
            "energy_reduction_vs_table_only": {
                stop: float(np.mean([ch["w_table_only_mean"] for ch in channels
                                     if ch["stop"] == stop]) /
                            np.mean([ch["w_mean"] for ch in channels if ch["stop"] == stop]))
                for stop in STOPS},
            "mean_over_best": {
                stop: float(np.median([ch["mean_over_best"] for ch in channels
                                       if ch["stop"] == stop])) for stop in STOPS},
            "n_cycles": n, "n_convergence_episodes": len(firsts),
            **(_oracle_summary(channels) if settle else {}),
            "cycles_to_converge_all": firsts, "max_cycles_to_converge": max(finite, default=None),
            "channels": channels}


def _oracle_summary(channels: list[dict]) -> dict:
    """Per scenario: the oracle's resolution (largest over the channels) per
    stop, the median settled energy over W_best per stop and the fraction
    of channels below W_best by more than the noise (noise-free and
    measured, see :func:`settled`)."""
    by = {s: [ch for ch in channels if ch["stop"] == s] for s in STOPS}
    return {"oracle_resolution_us": {s: max(ch["oracle_resolution_us"] for ch in by[s])
                                     for s in STOPS},
            "settled_over_best": {s: float(np.median([ch["settled_over_best"] for ch in by[s]]))
                                  for s in STOPS},
            "below_best_fraction": _below_fraction(channels),
            "understated_fraction": _understated(channels)}


def _below_fraction(channels: list[dict]) -> dict[str, float]:
    """Fraction of channels below W_best by more than the noise, noise-free
    and measured (:func:`settled`)."""
    return {k: float(np.mean([ch["below_best"][k] for ch in channels]))
            for k in ("noise_free", "measured")}


def _understated(channels: list[dict]) -> float:
    """Fraction of channels whose W_best is below its own pattern's
    expected energy (:data:`CHECK_NODES` points) by more than
    :data:`UNDERSTATED_REL`."""
    return float(np.mean([ch["best_over_own_pattern"] < 1.0 - UNDERSTATED_REL
                          for ch in channels]))


def _stay_fraction(w: np.ndarray, thr: np.ndarray) -> float:
    """Fraction of the cycles after the first one within the criterion
    that stay within it (probes and line-search trials cost energy)."""
    idx = np.nonzero(w <= thr)[0]
    if idx.size == 0:
        return 0.0
    return float(np.mean(w[idx[0]:] <= thr[idx[0]:]))


def print_tables(results: dict) -> None:
    """One rich table per scenario (plain text if rich is missing)."""
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # pragma: no cover
        print(json.dumps(results, indent=1))
        return
    con = Console(width=170)
    for name, res in results["scenarios"].items():
        red = res["energy_reduction_vs_uncontrolled"]
        t = Table(title=f"{name}: median {res['median_cycles_to_converge']:.1f} cycles to "
                        f"1.1 W_best, energy x{red['opening']:.0f} (open) / x{red['closing']:.0f} "
                        f"(close) below no brake")
        for col in ("cyl", "stop", "to 1.1 W_best", "to 2 W_best", "to 90 %", "W_best", "W first",
                    "W mean", "mean/best", "final/best", "settled/best", "x below no brake",
                    "x below table",
                    "v_impact [m/s]", "rebound [um]"):
            t.add_column(col, justify="right")
        for ch in res["channels"]:
            cyc = ch["cycles_to_converge"]
            cs = ch["cycles_to_90pct_reduction"]

            def fmt(v):
                return ",".join("-" if c is None else str(c) for c in v) if len(v) <= 4 else (
                    f"med {np.median([c if c is not None else 999 for c in v]):.0f} of {len(v)}")
            t.add_row(str(ch["cylinder"]), ch["stop"], fmt(cyc), fmt(ch["cycles_to_2_best"]),
                      fmt(cs), f"{ch['w_best']:.1e}", f"{ch['w_first']:.1e}",
                      f"{ch['w_mean']:.1e}", f"{ch['mean_over_best']:.1f}",
                      f"{ch['final_over_best']:.1f}", f"{ch.get('settled_over_best', math.nan):.2f}",
                      f"{ch['reduction_vs_no_brake']:.0f}", f"{ch['reduction_vs_table_only']:.1f}",
                      f"{ch['impact_velocity_m_s']:.3f}", f"{ch['rebound_height_m'] * 1e6:.1f}")
        con.print(t)


def make_ecus(seed: int, strategy: str = DEFAULT_STRATEGY, n_cylinders: int = 4
              ) -> tuple[Ecu, Ecu]:
    """The closed-loop ECU (``strategy``) and its TABLE_ONLY twin, same seed
    (same plants drawn from the scatter, same noise), ``n_cylinders``
    injectors fired in order 1..n."""
    order = (1, 3, 4, 2) if n_cylinders == 4 else tuple(range(1, n_cylinders + 1))
    cfg = EcuConfig(thermal=ThermalModel(mode="ramp", ramp_K_per_s=8.0),
                    n_cylinders=n_cylinders, firing_order=order)
    ecu = Ecu(cfg, seed=seed, strategy=strategy)
    table_ecu = Ecu(replace(cfg, mode=ControlMode.TABLE_ONLY), seed=seed)
    return ecu, table_ecu


def ref_key(ecu: Ecu, cylinder: int, phase: Phase, space: SearchSpace | PolishedSearch) -> str:
    """Cache key of one cylinder's references in one phase: its plant, the
    ripple, the search space and the phase's operating points (not the seed
    or the number of cylinders: the same injector has the same optimum)."""
    return json.dumps([repr(ecu.plants[cylinder - 1]), ecu.config.gas_ripple_rel, repr(space),
                       phase.u_V, phase.p_bar, list(phase.best_temps_C)])


def references(ecu: Ecu, seq: list[Phase], space: SearchSpace | PolishedSearch | None = None,
               cache: Path | None = None) -> dict[str, dict[int, list[Best]]]:
    """Offline references of every counted phase (see :func:`offline_references`).

    ``cache``: a JSON file of references per injector and phase
    (:func:`ref_key`); those found there are not searched again (the dense
    searches are expensive and do not depend on the strategy), new ones are
    added."""
    space = space or ORACLE_SEARCH
    store: dict = {}
    if cache is not None and cache.is_file():
        try:
            store = json.loads(cache.read_text())
        except (OSError, ValueError):
            store = {}
    out = {}
    for ph in seq:
        if not ph.counted:
            continue
        keys = {c: ref_key(ecu, c, ph, space) for c in range(1, ecu.n_cylinders + 1)}
        missing = [c for c, k in keys.items() if k not in store]
        if missing:
            found = offline_references(ecu, ph, space, missing)
            store.update({keys[c]: [vars(b) for b in refs] for c, refs in found.items()})
            if cache is not None:   # after every phase: an interrupted run keeps its searches
                cache.write_text(json.dumps(store))
        out[ph.name] = {c: [Best(**b) for b in store[k]] for c, k in keys.items()}
    return out


def score_all(seq: list[Phase], recs: dict[str, Record], trecs: dict[str, Record],
              refs: dict[str, dict[int, list[Best]]], ecu: Ecu | None = None
              ) -> dict[str, dict]:
    """:func:`score` of every counted phase, by name; with ``ecu`` (the
    plants the records ran on) also the settled checks (:func:`settled`)."""
    return {ph.name: score(ph, recs[ph.name], trecs[ph.name], refs[ph.name],
                           settled(ecu, ph, recs[ph.name], refs[ph.name]) if ecu else None)
            for ph in seq if ph.counted}


def oracle_check(scen: dict[str, dict]) -> dict:
    """Over every scenario: the fraction of channels below W_best by more
    than the noise (noise-free and measured; both should be 0) and the
    oracle's coarsest resolution [us]."""
    chans = [ch for res in scen.values() for ch in res["channels"]]
    return {"below_best_fraction": _below_fraction(chans),
            "oracle_resolution_us": max(ch["oracle_resolution_us"] for ch in chans),
            "understated_fraction": _understated(chans),
            "min_best_over_own_pattern": min(ch["best_over_own_pattern"] for ch in chans),
            "median_settled_over_best": float(np.median([ch["settled_over_best"]
                                                         for ch in chans]))}


def print_oracle_check(check: dict, polish: dict | None = None) -> None:
    """The check line the benchmarks print."""
    b = check["below_best_fraction"]
    print(f"oracle check: {b['noise_free']:.1%} of the channels settle below W_best by more "
          f"than {ORACLE_TOL_REL:.0%} (expected energy of the settled pattern), "
          f"{b['measured']:.1%} by more than 2 standard errors (mean of the last "
          f"{SETTLED_CYCLES} true energies); both should be 0. Oracle resolution "
          f"{check['oracle_resolution_us']:.2f} us; median settled/best "
          f"{check['median_settled_over_best']:.2f}", flush=True)
    print(f"  W_best below its own pattern's {CHECK_NODES}-point expected energy by more than "
          f"{UNDERSTATED_REL:.0%}: {check['understated_fraction']:.1%} of the channels "
          f"(lowest ratio {check['min_best_over_own_pattern']:.3f}; should be 0)", flush=True)
    if polish:
        n = sum(v["channels_lowered"] for v in polish.values())
        worst = max((v["max_drop_rel"] for v in polish.values()), default=0.0)
        print(f"  polish from the settled patterns lowered W_best on {n} channels, "
              f"by at most {worst:.1%}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--quick", action="store_true", help="shorter phases, 3 warm-up references")
    ap.add_argument("--seed", type=int, default=0, help="ECU seed (scatter and noise)")
    ap.add_argument("--strategy", choices=sorted(STRATEGIES), default=DEFAULT_STRATEGY,
                    help="search strategy of the optimisers (default %(default)s)")
    ap.add_argument("--refs-cache", type=Path, default=None, metavar="FILE.json",
                    help="reuse / store the offline references here (they do not depend "
                         "on the strategy)")
    ap.add_argument("--oracle", choices=sorted(ORACLES), default="polished",
                    help="W_best: 'polished' (grids, then Nelder-Mead on the seven-point "
                         "expectation, also from every settled pattern) or 'grid' (the "
                         "earlier 20 / 5 / 1 us grids on the three-point rule)")
    ns = ap.parse_args(argv)
    if ns.out is not None and not ns.out.parent.is_dir():
        print(f"bench_control: cannot write {ns.out}: no directory {ns.out.parent}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    seq = phases(ns.quick)
    ecu, table_ecu = make_ecus(ns.seed, ns.strategy)
    print("offline references (dense search per cylinder) ...", flush=True)
    space = ORACLES[ns.oracle]
    refs = references(ecu, seq, space, cache=ns.refs_cache)
    print(f"  done in {time.perf_counter() - t_start:.0f} s", flush=True)
    print(f"closed loop (CLOSED_LOOP_2D, strategy {ns.strategy}) ...", flush=True)
    recs = run_sequence(ecu, seq)
    print("table only (TABLE_ONLY, same seed) ...", flush=True)
    trecs = run_sequence(table_ecu, seq)
    polish = (polish_references(ecu, seq, [recs, trecs], refs, space)
              if isinstance(space, PolishedSearch) else None)
    results = {"seed": ns.seed, "quick": ns.quick, "strategy": ns.strategy,
               "scenarios": score_all(seq, recs, trecs, refs, ecu)}
    results["oracle"] = oracle_check(results["scenarios"]) | {"search": ns.oracle,
                                                             "polish": polish}
    results["n_learned"] = {c.cylinder: c.n_learned for c in ecu.controllers}
    results["runtime_s"] = time.perf_counter() - t_start
    print_tables(results)
    summary = {k: {"median_cycles_to_converge": v["median_cycles_to_converge"],
                   "median_cycles_to_2_best": v["median_cycles_to_2_best"],
                   "median_cycles_to_90pct_reduction": v["median_cycles_to_90pct_reduction"],
                   "energy_reduction_vs_uncontrolled": v["energy_reduction_vs_uncontrolled"],
                   "energy_reduction_vs_table_only": v["energy_reduction_vs_table_only"],
                   "mean_over_best": v["mean_over_best"],
                   "w_first_over_no_brake": v["w_first_over_no_brake"],
                   "settled_over_best": v["settled_over_best"],
                   "below_best_fraction": v["below_best_fraction"],
                   "oracle_resolution_us": v["oracle_resolution_us"]}
               for k, v in results["scenarios"].items()}
    print(json.dumps(summary, indent=1))
    print_oracle_check(results["oracle"], polish)
    if ns.out is not None:
        try:
            ns.out.write_text(json.dumps(results, indent=1))
        except OSError as exc:
            print(f"bench_control: cannot write {ns.out}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {ns.out}")
    print(f"total {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
