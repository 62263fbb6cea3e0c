"""SPSA run-to-run: simultaneous-perturbation gradient descent (Spall, 1992).

Each gradient estimate perturbs all coordinates at once by ``+-c_k`` (a
random sign per coordinate, Rademacher) and costs two engine cycles, one
perturbation per cycle: ``theta + c_k delta`` then ``theta - c_k delta``;
``g = (log W+ - log W-) / (2 c_k) * delta``. The update ``theta -= a_k g``
is bounded by ``max_step``. Gains follow Spall's recommended decay,
``a_k = a / (k + 1 + A)^0.602``, ``c_k = c / (k + 1)^0.101``. Worked on
``log W`` so that ``a`` is free of the energy's units.

Converged when the mean move over the last ``window`` updates falls below
``step_tol``, or after ``max_evals`` measurements; then ``theta`` (never
measured itself during the search) is held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from .base import PeerConfig, PeerStrategy, Search

__all__ = ["SPSAConfig", "SPSAStrategy"]


@dataclass(frozen=True)
class SPSAConfig(PeerConfig):
    """:class:`~.base.PeerConfig` plus the gains: ``a`` [unit^2 per log
    unit] (4: near the optimum log W changes by ~0.1-0.5 per unit, which
    then moves the pulse by about one unit at first),
    ``A`` (stability constant, ~10 % of the iterations), ``c`` [unit]
    (the perturbation: ``initial_step`` when None), and ``window``."""

    a: float = 4.0
    A: float = 2.0
    c: float | None = None
    window: int = 3
    max_evals: int = 24


class SPSAStrategy(PeerStrategy):
    """Run-to-run SPSA: one perturbed pattern per engine cycle."""

    name = "spsa"
    config_type = SPSAConfig

    def __init__(self, *args, **kwargs) -> None:
        self._g_est = np.zeros(2)
        super().__init__(*args, **kwargs)

    def _grad_estimate(self) -> np.ndarray:
        return self._g_est.copy()

    def _search(self, u0: np.ndarray, step: float) -> Search:
        cfg = cast(SPSAConfig, self._cfg)
        act = self._active()
        theta = u0.copy()
        c0 = cfg.c if cfg.c is not None else step
        moves: list[float] = []
        evals = 0
        k = 0
        while True:
            self._center = theta.copy()
            if evals + 2 > cfg.max_evals or (
                    len(moves) >= max(cfg.window, 4) and np.mean(moves[-cfg.window:]) < cfg.step_tol):
                return theta
            ck = c0 / (k + 1) ** 0.101
            ak = cfg.a / (k + 1 + cfg.A) ** 0.602
            delta = np.zeros(2)
            delta[act] = self._rng.choice((-1.0, 1.0), size=act.size)
            up, w_up = yield from self._eval(theta + ck * delta)
            dn, w_dn = yield from self._eval(theta - ck * delta)
            evals += 2
            span = up - dn
            g = np.zeros(2)
            for i in act:
                if abs(span[i]) > 1e-12:        # the box may have shortened a perturbation
                    g[i] = (math.log(max(w_up, 1e-300)) - math.log(max(w_dn, 1e-300))) / span[i]
            self._g_est = g
            new = self._clip_move(theta, theta - ak * g)
            moves.append(float(np.linalg.norm(new - theta)))
            theta = new
            k += 1
            self._iteration = k
