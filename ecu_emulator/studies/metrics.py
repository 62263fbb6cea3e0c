"""Closed-loop scores shared by the benchmarks and the fleet study.

* :func:`best_achievable`: the best energy one injector can reach at one
  operating point (``W_best``), per stop: the plain minimum, over a coarse,
  a fine and a local refine grid (:func:`..controller.calibration.search`),
  of the energy expected over the rail-pressure ripple (a three-point
  Gauss-Hermite rule), with absolute brake positions (from the nominal
  pressure's motion onset).
* :func:`cycles_until`: measurements from a start until an energy first
  meets a threshold (1-based; None = never within the record).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..controller.calibration import SearchSpace, ripple_quadrature, search
from ..plant import DrivePattern, InjectorParameters, OperatingPoint

__all__ = ["Best", "FLEET_SPACE", "QUICK_SPACE", "best_achievable", "cycles_until"]

STOPS = ("opening", "closing")

#: The fleet's W_best search, affordable per injector and operating point:
#: a 40 us coarse grid over the whole window (550 candidates), 5 us within
#: +-30 us of the best coarse point, 1 us within +-5 us of the best so far;
#: about 3,400 events per operating point with the three-point ripple rule
#: (the benchmark's default :class:`SearchSpace`, 20 / 5 / 1 us, about
#: 8,000). Like every grid search of a landscape with several narrow
#: valleys it finds a local minimum: the closest the reference gets to the
#: true best is that of the basin the coarse grid picks.
FLEET_SPACE = SearchSpace(coarse_s=40e-6, fine_s=5e-6, fine_half_s=30e-6, robust_fine_s=0.0,
                          refine_s=1e-6, refine_half_s=5e-6)
#: A smoke-test W_best (80 us coarse, 20 us within +-40 us, no refine; about
#: 600 events per operating point): for checking a set-up, not for numbers.
QUICK_SPACE = SearchSpace(coarse_s=80e-6, fine_s=20e-6, fine_half_s=40e-6, robust_fine_s=0.0,
                          refine_s=0.0)


@dataclass(frozen=True)
class Best:
    """Offline references of one injector at one operating point, per stop
    ("opening", "closing"): the best expected energy, the energy without a
    brake pulse, and the best pattern (t_p after switch-on/off, t_b) [us]."""

    w_best: dict[str, float]
    w_no_brake: dict[str, float]
    y_best_us: dict[str, tuple[float, float]]


def best_achievable(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                    space: SearchSpace = SearchSpace(), ripple_rel: float = 0.005) -> Best:
    """W_best of ``plant`` at ``op`` (see the module docstring).

    :param pattern: the drive pattern without brakes (main pulse, record).
    :param ripple_rel: RMS relative rail-pressure ripple the energy is
        averaged over (the ECU's ``gas_ripple_rel``). The ripple-free
        minimum sits on the knife edge of a cliff that a 0.5 % ripple moves
        by about 5 us; no fixed pattern achieves it on average.
    """
    ro, rc = search([plant], op, pattern, space, relative=False, robust=False,
                    ripple=ripple_quadrature(ripple_rel))
    return Best({"opening": ro.w, "closing": rc.w},
                {"opening": ro.w_no_brake, "closing": rc.w_no_brake},
                {"opening": (ro.t_p_s * 1e6, ro.t_b_s * 1e6),
                 "closing": (rc.t_p_s * 1e6, rc.t_b_s * 1e6)})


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
