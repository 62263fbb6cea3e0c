"""What the controller sees at the settled optimum: Eq. 16 against Eq. 15 on the scatter.

Specification:

* Injector ``index`` of a study seeded ``seed`` is the one-cylinder ECU of
  the fleet study (:func:`.fleet.injector_ecu`: plant drawn from the
  manufacturing scatter, acquisition noise and rail-pressure ripple from the
  same seed), at the fleet's first operating point (the ECU's initial one,
  the paper's Fig. 5 point).
* Its settled optimum is the best pattern of :func:`.metrics.best_achievable`
  (both stops; ``space``, by default :data:`.metrics.FLEET_SEARCH`), fired as
  a manual pattern every cycle. The first ``settle`` cycles bring the
  auto-zero and the Eq. 14 estimate to where they are after a controller
  has converged (the auto-zero averages 32 events); the next ``cycles`` are
  measured: per cycle and stop the energy the controller computes (Eq. 16,
  ``CylinderReport.w_open`` / ``w_close``, from the sampled, noisy event
  and the ripple-shifted plant) and the true one (Eq. 15, same window).
* Per stop: ``ratio`` = mean W16 / mean W15 over the measured cycles (the
  bias the optimiser sees: what it averages over repeated measurements),
  ``cycle_ratio_median`` (median over cycles of W16 / W15),
  ``w16_cv`` (standard deviation of W16 over mean W15: the per-cycle noise),
  ``w_best`` and the means.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..controller.calibration import SearchSpace
from ..ecu_types import PulsePatternUs
from .fleet import FleetSpec, injector_ecu
from .metrics import FLEET_SEARCH, STOPS, TwoStageSearch, best_achievable

__all__ = ["ObserverCheck", "check_injector", "summarize_checks"]


@dataclass(frozen=True)
class ObserverCheck:
    """Settings of one scatter check: study ``seed``, cycles to ``settle``
    before measuring, measured ``cycles``, the W_best ``space``."""

    seed: int = 0
    settle: int = 40
    cycles: int = 40
    space: SearchSpace | TwoStageSearch = FLEET_SEARCH

    def __post_init__(self) -> None:
        if self.settle < 0 or self.cycles < 2:
            raise ValueError("ObserverCheck needs settle >= 0 and cycles >= 2")


def _stop_stats(w16: np.ndarray, w15: np.ndarray, w_best: float) -> dict:
    m15 = float(np.mean(w15))
    return {"ratio": float(np.mean(w16)) / m15,
            "cycle_ratio_median": float(np.median(w16 / w15)),
            "w16_cv": float(np.std(w16)) / m15,
            "w16_mean": float(np.mean(w16)), "w15_mean": m15, "w_best": w_best}


def check_injector(index: int, check: ObserverCheck = ObserverCheck()) -> dict:
    """Eq. 16 against Eq. 15 for injector ``index`` at its settled optimum
    (see the module docstring); JSON-ready."""
    ecu = injector_ecu(FleetSpec(seed=check.seed), index)
    plant = ecu.plants[0]
    best = best_achievable(plant, ecu.config.initial_op,
                           ecu.drive_pattern(PulsePatternUs(0.0, 0.0, 0.0, 0.0)), check.space,
                           ecu.config.gas_ripple_rel)
    (tpo, tbo), (tpc, tbc) = best.y_best_us["opening"], best.y_best_us["closing"]
    ecu.set_manual_pattern(None, PulsePatternUs(tpo, tbo, tpc, tbc))
    w: dict[str, tuple[list[float], list[float]]] = {s: ([], []) for s in STOPS}
    for k in range(check.settle + check.cycles):
        cr = ecu.step().cylinders[0]
        if k >= check.settle:
            for s, (m, t) in (("opening", (cr.w_open, cr.w_open_true)),
                              ("closing", (cr.w_close, cr.w_close_true))):
                w[s][0].append(m)
                w[s][1].append(t)
    stops = {}
    for s in STOPS:
        w16, w15 = np.asarray(w[s][0], float), np.asarray(w[s][1], float)
        ok = np.isfinite(w16)
        stops[s] = _stop_stats(w16[ok], w15[ok], best.w_best[s])
        stops[s]["missing"] = int(np.sum(~ok))
    return {"index": index,
            "injector": {"r20_ohm": plant.coil.r20_ohm, "f_preload_N": plant.mechanics.f_preload_N,
                         "k_res_upper": plant.mechanics.k_res_upper,
                         "k_res_lower": plant.mechanics.k_res_lower},
            "y_best_us": {s: list(best.y_best_us[s]) for s in STOPS},
            "stops": stops}


def _worst(ratios: np.ndarray) -> float:
    """The ratio farthest from 1 (as a factor, either way)."""
    return float(ratios[int(np.argmax(np.abs(np.log(ratios))))])


def summarize_checks(results: Sequence[dict]) -> dict:
    """Per stop over the injectors: the median ratio, the worst (farthest
    from 1 either way), min, max, the median per-cycle noise, and how many
    injectors lie within 1.3x."""
    out: dict = {"injectors": len(results)}
    for s in STOPS:
        r = np.array([res["stops"][s]["ratio"] for res in results], float)
        cv = [res["stops"][s]["w16_cv"] for res in results]
        within = int(np.sum((r <= 1.3) & (r >= 1.0 / 1.3)))
        out[s] = {"median_ratio": float(np.median(r)), "worst_ratio": _worst(r),
                  "min_ratio": float(np.min(r)), "max_ratio": float(np.max(r)),
                  "median_w16_cv": float(np.median(cv)), "within_1.3": within,
                  "median_within_1.3": bool(1.0 / 1.3 <= float(np.median(r)) <= 1.3)}
    out["median_within_1.3_both"] = all(out[s]["median_within_1.3"] for s in STOPS)
    return out
