"""The calling convention every search strategy follows, and the shared
machinery of the peers of the paper's DFP.

A strategy tunes one brake pulse ``y = [t_p, t_b]`` [s] of one stop, one
measurement per engine cycle, as an ASK/TELL object (the convention of
:class:`~ecu_emulator.controller.dfp.DFPOptimiser`)::

    s = make_strategy(name, start, bounds, noise=sigma_W)
    every engine cycle:
        y = s.ask()          # [t_p, t_b] in s, always inside the bounds
        ...fire, measure W (Eq. 16)...
        s.tell(W)            # non-finite W: the same pattern is asked again

and ``reset(y0, mode)``, ``set_mode``, ``set_bounds``, ``translate``,
``snapshot()`` (a :class:`~ecu_emulator.controller.dfp.DFPSnapshot`),
``best_y``, ``best_W``, ``state`` (an
:class:`~ecu_emulator.controller.dfp.DFPState`), ``iteration``,
``n_converged``, ``n_reinit``, ``n_measurements`` and ``noise_estimate()``.

:class:`PeerStrategy` implements that convention once for the peers: each
peer only writes its search as a generator (``w = yield u`` per cycle, in
scaled units ``u``), which returns the point to hold when it has converged.
The base class then holds that point and watches its energy with a CUSUM
(:class:`~ecu_emulator.controller.monitor.LevelMonitor`); an alarm restarts the search from the
held point with the small ``recheck_step`` (counted in ``n_reinit``).

Coordinates: internally ``u = (y + offset) / scale_s`` where ``offset`` [s]
accumulates :meth:`PeerStrategy.translate` calls, so a translation moves
nothing the running generator knows. The snapshot's quasi-Newton fields
(``C``, ``k``, ``j``) are zero for the peers; ``grad`` is the strategy's
gradient estimate where it has one (SPSA), else zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Generator, Sequence

import numpy as np

from ..dfp import DFPSnapshot, DFPState, PatternBounds, SearchMode, Vector, _pair, same_array
from ..monitor import LevelMonitor, MonitorConfig

__all__ = ["PeerConfig", "PeerStrategy", "Search"]

#: A peer's search: yields scaled points, receives their energies, returns the point to hold.
Search = Generator[np.ndarray, float, np.ndarray]


@dataclass(frozen=True)
class PeerConfig:
    """Tuning shared by every peer strategy (lengths in scaled units).

    - ``scale_s`` [s per unit] per coordinate (t_p, t_b): as
      :class:`~ecu_emulator.controller.dfp.DFPConfig` (10 us by default; the
      controller passes its own tuning, 5 us / 15 us).
    - ``initial_step`` [unit]: the first perturbation after a reset.
    - ``recheck_step`` [unit]: the same after a change was detected in the
      hold (the optimum moved a little).
    - ``max_step`` [unit]: no single move goes farther from the current
      point (the landscape has a cliff next to its minimum).
    - ``step_tol`` [unit]: a search whose moves fall below this has converged.
    - ``max_evals``: a search holds its best point after this many
      measurements at the latest (run-to-run: exploring for ever costs energy).
    - ``noise_sigma`` [W]: prior standard deviation of one measurement (0 =
      unknown; the hold's monitor estimates it).
    - ``best_smoothing``: repeated measurements of the held point are
      averaged exponentially with this weight.
    - ``monitor``: the hold's CUSUM (:class:`~ecu_emulator.controller.monitor.MonitorConfig`).
    - ``seed``: of the strategy's own random numbers (SPSA's perturbations).
    """

    scale_s: tuple[float, float] = (10e-6, 10e-6)
    initial_step: float = 1.0
    recheck_step: float = 0.5
    max_step: float = 3.0
    step_tol: float = 0.25
    max_evals: int = 30
    noise_sigma: float = 0.0
    best_smoothing: float = 0.3
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.scale_s) != 2 or min(self.scale_s) <= 0:
            raise ValueError("scale_s needs two positive values [s per unit]")
        for name in ("initial_step", "recheck_step", "max_step", "step_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.max_evals < 3:
            raise ValueError("max_evals must be >= 3")
        if not 0.0 < self.best_smoothing <= 1.0:
            raise ValueError("best_smoothing must be in (0, 1]")


class PeerStrategy:
    """Ask/tell machinery of a peer strategy (see the module docstring).

    Subclasses implement :meth:`_search` and may override
    :meth:`_grad_estimate`. Parameters as :class:`DFPOptimiser`: ``y0``
    start [s], ``bounds`` (any object with ``lo``/``hi`` [s]), ``config``,
    ``mode``.
    """

    #: registry name, set by subclasses
    name = "peer"
    config_type: type[PeerConfig] = PeerConfig
    # set by reset() / _restart(), which __init__ calls
    _state: DFPState
    _req: np.ndarray
    _gen: Generator[np.ndarray, float, None]

    def __init__(self, y0: Vector, bounds, config: PeerConfig | None = None,
                 mode: SearchMode = SearchMode.TWO_D) -> None:
        self._cfg = config if config is not None else self.config_type()
        self._scale = np.asarray(self._cfg.scale_s, float)
        self._offset = np.zeros(2)
        self._mode = SearchMode(mode)
        self._set_box(bounds)
        self._rng = np.random.default_rng(self._cfg.seed)
        self._monitor = LevelMonitor(self._cfg.monitor)
        self.n_measurements = 0
        self.n_invalid = 0
        self.n_reinit = 0
        self.n_converged = 0
        self.n_clipped = 0
        self.n_stale = 0
        self._asked = False
        self._stale_pending = False
        self.reset(y0)

    # ------------------------------------------------------------ public

    @property
    def config(self) -> PeerConfig:
        return self._cfg

    @property
    def state(self) -> DFPState:
        return self._state

    @property
    def mode(self) -> SearchMode:
        return self._mode

    @property
    def iteration(self) -> int:
        """Search steps since the last reset (a strategy's own unit: NM
        iterations, SPSA gradient steps, BO acquisitions)."""
        return self._iteration

    @property
    def best_y(self) -> np.ndarray:
        """The held point once converged, else the lowest measured [s]."""
        return self._to_s(self._best_u)

    @property
    def best_W(self) -> float:
        return self._best_f

    @property
    def bounds(self) -> PatternBounds:
        return PatternBounds(_pair(self._lo_s), _pair(self._hi_s))

    def ask(self) -> np.ndarray:
        """Pattern [t_p, t_b] [s] for the next cycle, inside the bounds."""
        if self._state is DFPState.PRE_INIT:
            self._state = DFPState.GRADIENT
        uc = self._clip(self._req)
        if not self._asked and not same_array(uc, self._req):
            self.n_clipped += 1
        self._req = uc
        self._asked = True
        return self._to_s(uc)

    def tell(self, W: float) -> None:
        """Energy measured with the last asked pattern."""
        if not self._asked:
            if self._stale_pending:
                self._stale_pending = False
                self.n_stale += 1
                return
            raise RuntimeError(f"{type(self).__name__}.tell() without a preceding ask()")
        W = float(W)
        self._asked = False
        if not math.isfinite(W):
            self.n_invalid += 1
            return
        self.n_measurements += 1
        self._last_f = W
        self._record(self._req, W)
        self._req = self._gen.send(W)

    def reset(self, y0: Vector, mode: SearchMode | None = None) -> None:
        """Restart from ``y0`` [s]: everything measured is forgotten."""
        if mode is not None:
            self._mode = SearchMode(mode)
        u0 = (np.asarray(y0, float).reshape(2) + self._offset) / self._scale
        if not np.all(np.isfinite(u0)):
            raise ValueError(f"start pattern {tuple(y0)} is not finite")
        start = self._clip(u0)
        if not same_array(start, u0):
            self.n_clipped += 1
        self._best_u = start
        self._best_f = math.inf
        self._last_f = math.nan
        self._restart(start, self._cfg.initial_step)
        self._state = DFPState.PRE_INIT

    def set_mode(self, mode: SearchMode) -> None:
        """2-D <-> 1-D (t_b held): the search restarts from the best point."""
        mode = SearchMode(mode)
        if mode is not self._mode:
            self._mode = mode
            self._restart(self._best_u, self._cfg.initial_step)

    def set_bounds(self, bounds) -> None:
        """New box [s]; a best point outside it is clipped and the search
        restarts there (its energy forgotten)."""
        lo_old, hi_old = self._lo.copy(), self._hi.copy()
        self._set_box(bounds)
        if same_array(lo_old, self._lo) and same_array(hi_old, self._hi):
            return
        ub = self._clip(self._best_u)
        if not same_array(ub, self._best_u):
            self._best_u = ub
            self._best_f = math.inf
            self._restart(ub, self._cfg.initial_step)

    def translate(self, delta_s: Sequence[float], bounds) -> None:
        """The caller's origin moved by ``delta_s`` [s]: the asked patterns
        stay the same in absolute terms (see the module docstring)."""
        self._offset = self._offset + np.asarray(delta_s, float).reshape(2)
        self.set_bounds(bounds)

    def noise_estimate(self) -> float:
        """Standard deviation of one measurement [W]: the prior, or the
        hold monitor's estimate when larger."""
        est = self._monitor.noise_W()
        return max(self._cfg.noise_sigma, est if math.isfinite(est) else 0.0)

    def snapshot(self) -> DFPSnapshot:
        g = self._grad_estimate()
        return DFPSnapshot(
            state=self._state, mode=self._mode,
            next_y=_pair(self._to_s(self._clip(self._req))),
            y_j=_pair(self._to_s(self._center)),
            best_y=_pair(self.best_y), best_W=self._best_f,
            last_W=self._last_f, grad=_pair(g),
            grad_norm=float(np.linalg.norm(g)), C=((0.0, 0.0), (0.0, 0.0)), k=0, j=0,
            iteration=self._iteration, passes=0, n_measurements=self.n_measurements,
            n_invalid=self.n_invalid, n_takebacks=0, n_probe_repeats=0,
            n_reinit=self.n_reinit, n_converged=self.n_converged, n_update_skips=0,
            n_clipped=self.n_clipped, n_stale=self.n_stale,
            noise_sigma=self.noise_estimate())

    # ------------------------------------------------- for the subclasses

    def _search(self, u0: np.ndarray, step: float) -> Search:
        """The strategy's search from ``u0`` with first perturbation ``step``
        [unit]: yields points, receives energies, returns the point to hold."""
        raise NotImplementedError

    def _grad_estimate(self) -> np.ndarray:
        return np.zeros(2)

    def _active(self) -> np.ndarray:
        """Optimised coordinates: t_p, and t_b in 2-D; a point-like box freezes one."""
        idx = [0] if self._mode is SearchMode.ONE_D else [0, 1]
        return np.array([i for i in idx if self._hi[i] - self._lo[i] > 1e-9], dtype=int)

    def _point(self, anchor: np.ndarray, x_act: np.ndarray) -> np.ndarray:
        """Full 2-vector: ``anchor`` with the active coordinates set to ``x_act``."""
        u = anchor.copy()
        u[self._active()] = x_act
        return self._clip(u)

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(np.asarray(u, float), self._lo), self._hi)

    def _clip_move(self, frm: np.ndarray, to: np.ndarray) -> np.ndarray:
        """``to``, pulled back toward ``frm`` so the move is at most ``max_step``."""
        d = to - frm
        n = float(np.linalg.norm(d))
        if n > self._cfg.max_step:
            to = frm + d * (self._cfg.max_step / n)
        return self._clip(to)

    def _eval(self, u: np.ndarray):
        """One measurement at ``u`` (clipped); returns (point asked, W)."""
        self._req = self._clip(u)
        w = yield self._req
        return self._req.copy(), float(w)

    # ------------------------------------------------------------ private

    def _set_box(self, bounds) -> None:
        lo_s = np.asarray(bounds.lo, float).reshape(2)
        hi_s = np.asarray(bounds.hi, float).reshape(2)
        if not (np.all(np.isfinite(lo_s)) and np.all(np.isfinite(hi_s))) or np.any(hi_s < lo_s):
            raise ValueError(f"invalid bounds lo={tuple(lo_s)} hi={tuple(hi_s)} [s]")
        self._lo_s, self._hi_s = lo_s, hi_s
        self._lo = (lo_s + self._offset) / self._scale
        self._hi = (hi_s + self._offset) / self._scale

    def _to_s(self, u: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(u * self._scale - self._offset, self._lo_s), self._hi_s)

    def _record(self, u: np.ndarray, W: float) -> None:
        """Best point: the held one (smoothed) while holding, else the lowest measured."""
        if self._state is DFPState.CONVERGED:
            a = self._cfg.best_smoothing
            self._best_f = W if not math.isfinite(self._best_f) else (1 - a) * self._best_f + a * W
        elif W < self._best_f:
            self._best_u, self._best_f = u.copy(), W

    def _restart(self, u0: np.ndarray, step: float) -> None:
        if self._asked:
            self._stale_pending = True
        self._asked = False
        self._iteration = 0
        self._center = u0.copy()
        self._state = DFPState.GRADIENT
        self._gen = self._run(u0.copy(), step)
        self._req = next(self._gen)

    def _run(self, u0: np.ndarray, step: float):
        while True:
            if self._active().size:
                hold = yield from self._search(u0, step)
            else:
                hold = u0
            yield from self._hold(self._clip(hold))
            u0, step = self._best_u.copy(), self._cfg.recheck_step
            self._iteration = 0
            self.n_reinit += 1
            self._state = DFPState.RECHECK

    def _hold(self, u: np.ndarray):
        """Hold ``u`` until the monitor sees the level rise."""
        self.n_converged += 1
        self._state = DFPState.CONVERGED
        self._best_u, self._best_f = u.copy(), math.inf
        self._center = u.copy()
        self._monitor.reset()
        while True:
            _, w = yield from self._eval(self._best_u)
            if self._monitor.update(w):
                return
