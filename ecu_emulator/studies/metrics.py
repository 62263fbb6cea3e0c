"""Closed-loop scores shared by the benchmarks and the fleet study.

* :func:`best_achievable`: the best energy one injector can reach at one
  operating point (``W_best``), per stop: the plain minimum, over a coarse,
  a fine and a local refine grid (:func:`..controller.calibration.search`),
  of the energy expected over the rail-pressure ripple (a three-point
  Gauss-Hermite rule), with absolute brake positions (from the nominal
  pressure's motion onset); with a :class:`TwoStageSearch` the basin is
  located at the nominal pressure first and only its neighbourhood is
  searched with the ripple rule.
* :func:`cycles_until`: measurements from a start until an energy first
  meets a threshold (1-based; None = never within the record).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..controller.calibration import SearchSpace, no_brake, ripple_quadrature, search
from ..plant import DrivePattern, InjectorParameters, OperatingPoint

__all__ = ["Best", "FLEET_SEARCH", "QUICK_SEARCH", "TwoStageSearch", "best_achievable", "cycles_until"]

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
class Best:
    """Offline references of one injector at one operating point, per stop
    ("opening", "closing"): the best expected energy, the energy without a
    brake pulse, and the best pattern (t_p after switch-on/off, t_b) [us]."""

    w_best: dict[str, float]
    w_no_brake: dict[str, float]
    y_best_us: dict[str, tuple[float, float]]


def best_achievable(plant: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
                    space: SearchSpace | TwoStageSearch = SearchSpace(),
                    ripple_rel: float = 0.005) -> Best:
    """W_best of ``plant`` at ``op`` (see the module docstring).

    :param pattern: the drive pattern without brakes (main pulse, record).
    :param space: one :class:`SearchSpace` searched with the ripple rule
        throughout, or a :class:`TwoStageSearch`.
    :param ripple_rel: RMS relative rail-pressure ripple the energy is
        averaged over (the ECU's ``gas_ripple_rel``). The ripple-free
        minimum sits on the knife edge of a cliff that a 0.5 % ripple moves
        by about 5 us; no fixed pattern achieves it on average.
    """
    ripple = ripple_quadrature(ripple_rel)
    if isinstance(space, TwoStageSearch):
        lo, lc = search([plant], op, pattern, space.locate, relative=False, robust=False)
        nb = no_brake([plant], [op], pattern)[0]
        space = space.polish_space((lo.t_p_s - nb.lift_off_s, lo.t_b_s),
                                   (lc.t_p_s - nb.release_s, lc.t_b_s))
    ro, rc = search([plant], op, pattern, space, relative=False, robust=False, ripple=ripple)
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
