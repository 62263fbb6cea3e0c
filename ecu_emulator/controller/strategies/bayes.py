"""Bayesian optimisation run-to-run (in the manner of Moya-Lasheras &
Sagues, IEEE/ASME TMech 25(6), 2020).

A Gaussian-process surrogate of ``log W`` over the pulse coordinates is
refitted after every engine cycle on the last ``window`` measurements
(scikit-learn's ``GaussianProcessRegressor``; kernel: constant x Matern 5/2
+ ``WhiteKernel``, the noise term, so repeated measurements of one pattern
are averaged by the model instead of trusted singly). The next pattern
minimises a lower confidence bound ``mu - kappa sigma`` with a small
``kappa`` (run-to-run: every exploratory cycle costs its energy, so the
acquisition leans on exploitation) over a grid inside a trust region of
radius ``max_step`` around the incumbent (the posterior-mean minimum among
the measured points) and the box.

Converged when the acquisition's choice lies within ``step_tol`` of the
incumbent (the model expects nothing better nearby), or after
``max_evals`` measurements; the incumbent is held. Old points are
forgotten: the window drops the oldest, and a change detected in the hold
(or any reset) starts a new window.

The length scales are fixed (in scaled units, the width of the energy's
valley); amplitude and noise level are fitted (``optimise`` True) by the
regressor's L-BFGS on the log marginal likelihood.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass
from typing import cast

import numpy as np

from .base import PeerConfig, PeerStrategy, Search

__all__ = ["BayesConfig", "BayesStrategy"]


@dataclass(frozen=True)
class BayesConfig(PeerConfig):
    """:class:`~.base.PeerConfig` plus the surrogate's tuning.

    - ``length_scale`` [unit] per coordinate: 2 units (10 us / 30 us with
      the controller's scale): the valley is some 5 units wide.
    - ``noise_level`` [log units^2, normalised]: the WhiteKernel's start
      value; ``kappa``: exploration weight of the LCB (1.0, small);
      ``window``: points kept (16); ``grid``: candidates per coordinate in
      the trust region (11); ``min_points``: measurements before the
      convergence test applies (n + 2).
    """

    length_scale: tuple[float, float] = (2.0, 2.0)
    noise_level: float = 0.05
    kappa: float = 1.0
    window: int = 16
    grid: int = 11
    optimise: bool = True
    max_evals: int = 20


class BayesStrategy(PeerStrategy):
    """Run-to-run Bayesian optimisation with a GP surrogate and LCB."""

    name = "bayes"
    config_type = BayesConfig

    def _search(self, u0: np.ndarray, step: float) -> Search:
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        cfg = cast(BayesConfig, self._cfg)
        act = self._active()
        ls = np.asarray(cfg.length_scale, float)[act]
        kernel = (ConstantKernel(1.0, (1e-2, 1e2)) *
                  Matern(length_scale=ls, length_scale_bounds="fixed", nu=2.5) +
                  WhiteKernel(cfg.noise_level, (1e-4, 1.0)))
        data: deque[tuple[np.ndarray, float]] = deque(maxlen=cfg.window)
        # start: the given point and one step along each active coordinate
        first = [u0[act].copy()]
        for i in range(act.size):
            e = np.zeros(act.size)
            e[i] = step if self._hi[act[i]] - u0[act[i]] >= step else -step
            first.append(u0[act] + e)
        evals = 0
        for x in first:
            u, w = yield from self._eval(self._point(u0, x))
            data.append((u[act], math.log(max(w, 1e-300))))
            evals += 1
        while True:
            X = np.array([d[0] for d in data])
            y = np.array([d[1] for d in data])
            gp = GaussianProcessRegressor(kernel, normalize_y=True, alpha=1e-8,
                                          optimizer="fmin_l_bfgs_b" if cfg.optimise else None)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")     # convergence notes of L-BFGS at the bounds
                gp.fit(X, y)
            inc = X[int(np.argmin(gp.predict(X)))]
            self._center = self._point(u0, inc)
            cand = self._candidates(u0, act, inc)
            mu, sd = gp.predict(cand, return_std=True)
            nxt = cand[int(np.argmin(mu - cfg.kappa * sd))]
            if evals >= cfg.max_evals or (evals >= act.size + 2 and
                                          float(np.linalg.norm(nxt - inc)) < cfg.step_tol):
                return self._point(u0, inc)
            self._iteration += 1
            u, w = yield from self._eval(self._point(u0, nxt))
            data.append((u[act], math.log(max(w, 1e-300))))
            evals += 1

    def _candidates(self, u0: np.ndarray, act: np.ndarray, inc: np.ndarray) -> np.ndarray:
        """Grid over the trust region around ``inc`` within the box (active coordinates)."""
        cfg = cast(BayesConfig, self._cfg)
        r = cfg.max_step
        axes = []
        for k, i in enumerate(act):
            lo = max(self._lo[i], inc[k] - r)
            hi = min(self._hi[i], inc[k] + r)
            axes.append(np.unique(np.append(np.linspace(lo, hi, cfg.grid), inc[k])))
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)
