"""Nelder-Mead run-to-run (after Tsai, Koch & Saif, CDC 2008).

The simplex method needs no gradient and moves one vertex at a time, so in
run-to-run use each engine cycle evaluates exactly one new vertex: the
start simplex costs n + 1 cycles, every reflection, expansion or
contraction one, a shrink n. Worked on ``log W`` (the landscape is
multiplicative). Against the noise of a run-to-run measurement:

* every move is at most ``max_step`` long (one reflection cannot throw the
  pulse over the cliff next to the minimum);
* when the simplex shrinks, its best vertex is measured again and its value
  averaged (a lucky low reading cannot anchor the simplex for ever);
* converged when the simplex is smaller than ``step_tol`` or its values
  spread less than ``f_tol`` (log units: flat within the noise), or after
  ``max_evals`` measurements; then the best vertex is held.

Coefficients: the standard reflection 1, expansion 2, contraction 0.5,
shrink 0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from .base import PeerConfig, PeerStrategy, Search

__all__ = ["NelderMeadConfig", "NelderMeadStrategy"]


@dataclass(frozen=True)
class NelderMeadConfig(PeerConfig):
    """:class:`~.base.PeerConfig` plus the simplex coefficients and
    ``f_tol`` (log units; 0.1 = the measured energy's noise floor)."""

    alpha: float = 1.0
    gamma: float = 2.0
    rho: float = 0.5
    sigma: float = 0.5
    f_tol: float = 0.1


def _log(w: float) -> float:
    return math.log(max(w, 1e-300))


class NelderMeadStrategy(PeerStrategy):
    """Run-to-run Nelder-Mead: one simplex vertex per engine cycle."""

    name = "nelder_mead"
    config_type = NelderMeadConfig

    def _search(self, u0: np.ndarray, step: float) -> Search:
        cfg = cast(NelderMeadConfig, self._cfg)
        act = self._active()
        n = act.size
        x0 = u0[act].copy()
        pts = [x0]
        for i in range(n):
            e = np.zeros(n)
            # away from a bound when there is no room on the high side
            e[i] = step if self._hi[act[i]] - x0[i] >= step else -step
            pts.append(x0 + e)
        simplex: list[tuple[np.ndarray, float]] = []
        evals = 0
        for p in pts:
            u, w = yield from self._eval(self._point(u0, p))
            simplex.append((u[act], _log(w)))
            evals += 1

        def ev(x):
            return self._eval(self._point(u0, x))

        while True:
            simplex.sort(key=lambda t: t[1])
            self._center = self._point(u0, simplex[0][0])
            xs = np.array([s[0] for s in simplex])
            fs = np.array([s[1] for s in simplex])
            diam = float(np.max(np.linalg.norm(xs - xs[0], axis=1)))
            if diam < cfg.step_tol or fs[-1] - fs[0] < cfg.f_tol or evals >= cfg.max_evals:
                return self._point(u0, simplex[0][0])
            self._iteration += 1
            c = xs[:-1].mean(axis=0)
            xw, fw = simplex[-1]
            xr = self._act_clip(u0, act, c, c + cfg.alpha * (c - xw))
            u, w = yield from ev(xr)
            xr, fr = u[act], _log(w)
            evals += 1
            if fr < fs[0]:
                xe = self._act_clip(u0, act, c, c + cfg.gamma * (xr - c))
                u, w = yield from ev(xe)
                evals += 1
                fe = _log(w)
                simplex[-1] = (u[act], fe) if fe < fr else (xr, fr)
                continue
            if fr < fs[-2]:
                simplex[-1] = (xr, fr)
                continue
            xc = c + cfg.rho * ((xr if fr < fw else xw) - c)
            u, w = yield from ev(xc)
            evals += 1
            fc = _log(w)
            if fc < min(fr, fw):
                simplex[-1] = (u[act], fc)
                continue
            # shrink toward the best vertex, which is measured again first
            u, w = yield from ev(simplex[0][0])
            evals += 1
            simplex[0] = (simplex[0][0], 0.5 * (simplex[0][1] + _log(w)))
            for k in range(1, len(simplex)):
                xk = simplex[0][0] + cfg.sigma * (simplex[k][0] - simplex[0][0])
                u, w = yield from ev(xk)
                evals += 1
                simplex[k] = (u[act], _log(w))

    def _act_clip(self, u0: np.ndarray, act: np.ndarray, frm: np.ndarray,
                  to: np.ndarray) -> np.ndarray:
        """Active coordinates of ``to`` after the ``max_step`` and box limits."""
        return self._clip_move(self._point(u0, frm), self._point(u0, to))[act]
