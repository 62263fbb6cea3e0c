"""Closed-loop scores shared by the benchmarks and the fleet study.

* :func:`best_achievable`: the best energy one injector can reach at one
  operating point (``W_best``), per stop: the plain minimum, over a coarse,
  a fine and a local refine grid (:func:`..controller.calibration.search`),
  of the energy expected over the rail-pressure ripple (a three-point
  Gauss-Hermite rule), with absolute brake positions (from the nominal
  pressure's motion onset); with a :class:`TwoStageSearch` the basin is
  located at the nominal pressure first and only its neighbourhood is
  searched with the ripple rule; with a :class:`PolishedSearch` (the
  benchmarks' oracle) the basin is located the same way and the minimum of
  the expected energy (seven-point rule) is then polished by Nelder-Mead
  from the best points of a ripple grid around it and from any given
  patterns (the settled patterns of the strategies:
  :func:`polish_from`), with its resolution (final simplex size) reported.
* Why a polish and seven points: near the optimum the energy grows by 100x
  within 1 % of rail pressure (a brake a few us late lets the needle hit);
  the three-point rule understates the expectation there by up to a
  quarter, and a grid minimum of it sits exactly where it does (so the
  grids' W_best was up to 30 % below the true expected energy of its own
  pattern, and a strategy's settled pattern could beat that pattern).
* :func:`expected_energy`: the expected energy (and its spread over the
  ripple) of given patterns, noise-free, on the oracle's own rule: what a
  held pattern costs on average, comparable with ``W_best``.
* :func:`below_best`: whether a settled channel falls below ``W_best`` by
  more than the noise, noise-free (its pattern's expected energy against
  the oracle's tolerance) and measured (the mean of its last true energies
  against twice their standard error over the ripple).
* :func:`cycles_until`: measurements from a start until an energy first
  meets a threshold (1-based; None = never within the record).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import minimize

from ..controller.calibration import (SearchSpace, _around, _members, evaluate_candidates,
                                      no_brake, ripple_quadrature, search)
from ..plant import DrivePattern, InjectorParameters, OperatingPoint

__all__ = ["Best", "FLEET_SEARCH", "ORACLE_SEARCH", "PolishedSearch", "QUICK_ORACLE",
           "QUICK_SEARCH", "TwoStageSearch", "below_best", "best_achievable", "cycles_until",
           "expected_energy", "polish_from"]

STOPS = ("opening", "closing")

@dataclass(frozen=True)
class TwoStageSearch:
    """An affordable W_best: locate the basin at the nominal rail pressure
    only (one event per candidate: ``locate``, a coarse and a fine grid),
    then polish with the ripple rule within +-``polish_half_s`` of it in both
    coordinates (a coarse, a fine and a refine grid of its own). All [s]."""

    locate: SearchSpace = SearchSpace(coarse_s=20e-6, fine_s=5e-6, robust_fine_s=0.0,
                                      refine_s=0.0)
    polish_half_s: float = 40e-6
    polish_coarse_s: float = 10e-6
    polish_fine_s: float = 2e-6
    polish_fine_half_s: float = 10e-6
    polish_refine_s: float = 1e-6
    polish_refine_half_s: float = 3e-6

    def polish_space(self, a_s: tuple[float, float], tb_s: tuple[float, float]) -> SearchSpace:
        """The polish grids around the located (position after onset,
        width) of each stop: ``a_s`` opening, ``tb_s`` closing."""
        h = self.polish_half_s

        def win(c: float) -> tuple[float, float]:
            return (c - h, c + h)
        return SearchSpace(open_after_onset_s=win(a_s[0]), open_tb_s=(max(a_s[1] - h, 1e-6), a_s[1] + h),
                           close_after_onset_s=win(tb_s[0]),
                           close_tb_s=(max(tb_s[1] - h, 1e-6), tb_s[1] + h),
                           coarse_s=self.polish_coarse_s, fine_s=self.polish_fine_s,
                           fine_half_s=self.polish_fine_half_s, robust_fine_s=0.0,
                           refine_s=self.polish_refine_s, refine_half_s=self.polish_refine_half_s)


#: The fleet's W_best: 20 us then 5 us (within +-20 us) at the nominal
#: pressure (about 2,300 events), then 10 / 2 / 1 us within +-40 us with
#: the three-point ripple rule (about 1,500 events): some 3,800 events per
#: operating point, against 8,000 for the benchmark's one-stage 20 / 5 / 1 us
#: search with the ripple everywhere.
FLEET_SEARCH = TwoStageSearch()

#: A smoke-test W_best (80 / 20 us located, 10 / 5 us polished within
#: +-20 us; about 500 events per operating point): for checking a set-up,
#: not for numbers.
QUICK_SEARCH = TwoStageSearch(
    locate=SearchSpace(coarse_s=80e-6, fine_s=20e-6, fine_half_s=40e-6, robust_fine_s=0.0,
                       refine_s=0.0),
    polish_half_s=20e-6, polish_coarse_s=10e-6, polish_fine_s=5e-6, polish_fine_half_s=5e-6,
    polish_refine_s=0.0)


@dataclass(frozen=True)
class PolishedSearch:
    """The benchmarks' W_best: locate the basin at the nominal rail pressure
    (``locate``, a coarse and a fine grid, one event per candidate), then
    minimise the expected energy over the ripple with a ``ripple_nodes``
    Gauss-Hermite rule: a square grid of ``grid_step_s`` within
    +-``grid_half_s`` of the located point, then Nelder-Mead (scipy) from
    its ``n_starts`` best points (and from any patterns given to
    :func:`best_achievable` / :func:`polish_from`), initial simplex
    ``simplex_s``, stopping when the simplex is within ``xatol_s`` and the
    energies within ``fatol_rel`` of the best, or after ``max_evals``
    evaluations; the best run is restarted once from its end with a
    ``simplex_s / 4`` simplex (Nelder-Mead can stall on a steep valley
    floor). All times [s]."""

    locate: SearchSpace = SearchSpace(coarse_s=20e-6, fine_s=5e-6, robust_fine_s=0.0,
                                      refine_s=0.0)
    ripple_nodes: int = 7
    grid_half_s: float = 30e-6
    grid_step_s: float = 10e-6
    n_starts: int = 2
    simplex_s: float = 6e-6
    xatol_s: float = 0.2e-6
    fatol_rel: float = 2e-4
    max_evals: int = 120


#: The benchmarks' oracle (bench_control, bench_optimisers): about 2,700
#: events to locate, 2 x 49 x 7 on the ripple grid and some 2 x 3 x 60 x 7
#: in the polish, about 5,000 events per operating point.
ORACLE_SEARCH = PolishedSearch()

#: A smoke-size oracle (40 / 10 us located, a 3 x 3 ripple grid of 10 us,
#: one Nelder-Mead start, 1 us tolerance): for tests, not for numbers.
QUICK_ORACLE = PolishedSearch(
    locate=SearchSpace(coarse_s=40e-6, fine_s=10e-6, fine_half_s=30e-6, robust_fine_s=0.0,
                       refine_s=0.0),
    grid_half_s=10e-6, n_starts=1, xatol_s=1e-6, fatol_rel=1e-3, max_evals=60)


@dataclass(frozen=True)
class Best:
    """Offline references of one injector at one operating point, per stop
    ("opening", "closing"): the best expected energy, the energy without a
    brake pulse, the best pattern (t_p after switch-on/off, t_b) [us] and
    the search's resolution there [us] (the grid step, or the final
    Nelder-Mead simplex's largest extent; 0 = not reported)."""

    w_best: dict[str, float]
    w_no_brake: dict[str, float]
    y_best_us: dict[str, tuple[float, float]]
    resolution_us: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in STOPS})


def _stop_candidates(stop: str, y_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(opening, closing) candidate arrays for patterns of one stop."""
    empty = np.zeros((0, 2))
    return (y_s, empty) if stop == "opening" else (empty, y_s)


def expected_energy(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                    stop: str, y_us: Sequence[Sequence[float]], ripple_rel: float = 0.005,
                    nodes: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Expected energy of ``stop`` (and its standard deviation over the
    ripple) for each pattern ``(t_p, t_b)`` [us, t_p after switch-on/off]
    in ``y_us``, noise-free, with a ``nodes``-point ripple rule.

    :param pattern: the drive pattern without brakes (main pulse, record).
    """
    y_s = np.asarray(y_us, float).reshape(-1, 2) * 1e-6
    ripple = ripple_quadrature(ripple_rel, nodes)
    m_params, m_ops, m_w = _members([plant], op, ripple)
    o, c = _stop_candidates(stop, y_s)
    # one event per ripple node: evaluate_candidates weights them; the
    # second moment needs the energies per node
    per_node = []
    for mop in m_ops:
        wo, wc = evaluate_candidates([plant], mop, o, c, pattern)
        per_node.append(wo if stop == "opening" else wc)
    w = np.array(per_node)                      # (nodes, n patterns)
    mean = m_w @ w
    var = np.maximum(m_w @ w ** 2 - mean ** 2, 0.0)
    return mean, np.sqrt(var)


class _Objective:
    """The expected energy of one stop as a function of (t_p, t_b) [us],
    normalised by ``scale``; negative times cost as much as no brake."""

    def __init__(self, plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                 stop: str, ripple_rel: float, nodes: int, scale: float, w_no_brake: float):
        self.args = (plant, op, pattern, stop)
        self.ripple_rel, self.nodes = ripple_rel, nodes
        self.scale, self.penalty = scale, w_no_brake / scale

    def many(self, y_us: np.ndarray) -> np.ndarray:
        y_us = np.asarray(y_us, float).reshape(-1, 2)
        ok = np.all(y_us >= 0.0, axis=1)
        out = np.full(len(y_us), self.penalty)
        if ok.any():
            plant, op, pattern, stop = self.args
            o, c = _stop_candidates(stop, y_us[ok] * 1e-6)
            wo, wc = evaluate_candidates([plant], op, o, c, pattern,
                                         ripple=ripple_quadrature(self.ripple_rel, self.nodes))
            out[ok] = (wo if stop == "opening" else wc) / self.scale
        return out

    def __call__(self, y_us: np.ndarray) -> float:
        return float(self.many(y_us)[0])


def _nelder_mead(f: _Objective, y0_us: np.ndarray, simplex_us: float, space: PolishedSearch
                 ) -> tuple[np.ndarray, float, float]:
    """One Nelder-Mead run: (best pattern [us], its normalised energy, the
    final simplex's largest extent from its best vertex [us])."""
    y0 = np.asarray(y0_us, float)
    simplex = np.array([y0, y0 + [simplex_us, 0.0], y0 + [0.0, simplex_us]])
    res = minimize(f, y0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": space.xatol_s * 1e6,
                            "fatol": space.fatol_rel, "maxfev": space.max_evals})
    verts = res.final_simplex[0]
    extent = float(np.max(np.abs(verts - verts[0])))
    return np.asarray(res.x, float), float(res.fun), extent


def _polish_stop(f: _Objective, starts_us: list[np.ndarray], space: PolishedSearch
                 ) -> tuple[np.ndarray, float, float]:
    """Nelder-Mead from every start, then once more from the best end."""
    runs = [_nelder_mead(f, y, space.simplex_s * 1e6, space) for y in starts_us]
    y, w, _ = min(runs, key=lambda r: r[1])
    y2, w2, ext2 = _nelder_mead(f, y, space.simplex_s * 1e6 / 4, space)
    return (y2, w2, ext2) if w2 <= w else (y, w, ext2)


def _polished(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
              space: PolishedSearch, ripple_rel: float,
              starts_us: dict[str, Sequence[Sequence[float]]] | None) -> Best:
    lo, lc = search([plant], op, pattern, space.locate, relative=False, robust=False)
    ripple = ripple_quadrature(ripple_rel, space.ripple_nodes)
    m_params, m_ops, m_w = _members([plant], op, ripple)
    nb = no_brake(m_params, m_ops, pattern)
    w_nb = {"opening": float(m_w @ [x.w_open for x in nb]),
            "closing": float(m_w @ [x.w_close for x in nb])}
    out: dict[str, dict] = {"w": {}, "y": {}, "res": {}}
    for stop, located in (("opening", lo), ("closing", lc)):
        centre = np.array([located.t_p_s, located.t_b_s]) * 1e6
        grid = _around(centre, space.grid_half_s * 1e6, space.grid_step_s * 1e6)
        grid = grid[grid[:, 1] >= 1.0]
        f = _Objective(plant, op, pattern, stop, ripple_rel, space.ripple_nodes,
                       max(located.w, 1e-12), w_nb[stop])
        wg = f.many(grid)
        order = np.argsort(wg)
        starts = [grid[k] for k in order[:space.n_starts]]
        starts += [np.asarray(y, float) for y in (starts_us or {}).get(stop, ())]
        y, w, ext = _polish_stop(f, starts, space)
        if wg[order[0]] < w:                     # never worse than the grid
            y, w, ext = grid[order[0]], float(wg[order[0]]), space.grid_step_s * 1e6
        out["w"][stop], out["y"][stop], out["res"][stop] = w * f.scale, y, ext
    return Best({s: float(out["w"][s]) for s in STOPS}, w_nb,
                {s: (float(out["y"][s][0]), float(out["y"][s][1])) for s in STOPS},
                {s: float(out["res"][s]) for s in STOPS})


def best_achievable(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                    space: SearchSpace | TwoStageSearch | PolishedSearch = SearchSpace(),
                    ripple_rel: float = 0.005,
                    starts_us: dict[str, Sequence[Sequence[float]]] | None = None) -> Best:
    """W_best of ``plant`` at ``op`` (see the module docstring).

    :param pattern: the drive pattern without brakes (main pulse, record).
    :param space: one :class:`SearchSpace` searched with the ripple rule
        throughout, a :class:`TwoStageSearch` or a :class:`PolishedSearch`.
    :param ripple_rel: RMS relative rail-pressure ripple the energy is
        averaged over (the ECU's ``gas_ripple_rel``). The ripple-free
        minimum sits on the knife edge of a cliff that a 0.5 % ripple moves
        by about 5 us; no fixed pattern achieves it on average.
    :param starts_us: per stop, further (t_p, t_b) [us] the polish starts
        from (a :class:`PolishedSearch` only).
    """
    if isinstance(space, PolishedSearch):
        return _polished(plant, op, pattern, space, ripple_rel, starts_us)
    ripple = ripple_quadrature(ripple_rel)
    if isinstance(space, TwoStageSearch):
        lo, lc = search([plant], op, pattern, space.locate, relative=False, robust=False)
        nb = no_brake([plant], [op], pattern)[0]
        space = space.polish_space((lo.t_p_s - nb.lift_off_s, lo.t_b_s),
                                   (lc.t_p_s - nb.release_s, lc.t_b_s))
    res = space.refine_s or space.fine_s         # the last grid's step
    ro, rc = search([plant], op, pattern, space, relative=False, robust=False, ripple=ripple)
    return Best({"opening": ro.w, "closing": rc.w},
                {"opening": ro.w_no_brake, "closing": rc.w_no_brake},
                {"opening": (ro.t_p_s * 1e6, ro.t_b_s * 1e6),
                 "closing": (rc.t_p_s * 1e6, rc.t_b_s * 1e6)},
                {s: res * 1e6 for s in STOPS})


def polish_from(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                best: Best, starts_us: dict[str, Sequence[Sequence[float]]],
                space: PolishedSearch = ORACLE_SEARCH, ripple_rel: float = 0.005,
                margin: float = 0.05) -> Best:
    """``best`` polished further from other patterns (the strategies'
    settled ones): per stop, Nelder-Mead from each start whose expected
    energy is within ``margin`` (relative) of ``W_best`` or below it; the
    lower of the two results is kept. Starts far above ``W_best`` are not
    searched (they cannot show the oracle above them)."""
    w, y, res = dict(best.w_best), dict(best.y_best_us), dict(best.resolution_us)
    for stop in STOPS:
        pts = np.asarray(starts_us.get(stop, ()), float).reshape(-1, 2)
        if not len(pts):
            continue
        f = _Objective(plant, op, pattern, stop, ripple_rel, space.ripple_nodes,
                       max(w[stop], 1e-12), best.w_no_brake[stop])
        wp = f.many(pts)
        near = [p for p, v in zip(pts, wp) if v <= 1.0 + margin]
        if not near:
            continue
        yn, wn, ext = _polish_stop(f, near, space)
        if wn < 1.0:
            w[stop], y[stop], res[stop] = wn * f.scale, (float(yn[0]), float(yn[1])), ext
    return Best(w, dict(best.w_no_brake), y, res)


def below_best(w_best: float, w_settled: float, tol_rel: float, w_measured: Sequence[float],
               sd_settled: float) -> dict[str, bool]:
    """Whether a settled channel falls below ``w_best`` by more than the
    noise: ``noise_free``, its pattern's expected energy ``w_settled`` by
    more than ``tol_rel`` (the oracle's quadrature and resolution);
    ``measured``, the mean of its last true energies ``w_measured`` by more
    than twice their standard error (``sd_settled``, the spread of the
    settled pattern's energy over the ripple, over sqrt(n))."""
    n = max(len(w_measured), 1)
    se = sd_settled / math.sqrt(n)
    return {"noise_free": bool(w_settled < w_best * (1.0 - tol_rel)),
            "measured": bool(float(np.mean(w_measured)) < w_best - 2.0 * se)}


def cycles_until(w: np.ndarray, thr: np.ndarray | float, starts: list[int]) -> list[int | None]:
    """Per start index: 1-based count of measurements from the start until
    ``w <= thr`` (None: never within the record)."""
    w = np.asarray(w, float)
    thr = np.broadcast_to(np.asarray(thr, float), w.shape)
    out = []
    for s in starts:
        idx = np.nonzero(w[s:] <= thr[s:])[0]
        out.append(int(idx[0]) + 1 if idx.size else None)
    return out
