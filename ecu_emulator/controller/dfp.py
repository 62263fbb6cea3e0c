"""Davidon-Fletcher-Powell optimiser of the brake pulse (paper sections 5.1-5.2).

One optimiser tunes one brake pulse ``y = [t_p, t_b]`` [s] (position, width;
Eqs. 17-18) of one stop (opening or closing) of one injector. It is an
ASK/TELL state machine, one measurement per engine cycle, as on the paper's
FPGA::

    opt = DFPOptimiser(y0=lut_start, bounds=PatternBounds(lo, hi))
    every engine cycle:
        y = opt.ask()          # pattern [t_p, t_b] in s to apply this cycle
        ...fire the injector, measure W (Eq. 16)...
        opt.tell(W)

Every number the algorithm needs is a real measurement: each component of the
finite-difference gradient costs one (forward) or two (central) cycles, each
line-search point costs one cycle.

Coordinates. ``t_p`` and ``t_b`` are ~1e-4 s; the paper's ``C = I`` and any
fixed step size are meaningless in seconds. Internally everything runs in
*scaled* coordinates ``z = y / scale`` with ``scale = DFPConfig.scale_s``
(default 10 us per unit), so steps, ``C`` and the gradient are in "units"
(1 unit = 10 us by default) and W per unit. Only ``ask()``/``best_y`` and the
bounds speak seconds.

Algorithm (paper section 5.2, in scaled coordinates):

* Pre-initialisation (``reset(y0)``): start point x_1 from the look-up table,
  ``C = I`` scaled (``c0 * I``, see below), k = j = 1.
* Optimisation step: gradient at y_j by finite differences; if the projected
  gradient norm is below epsilon the optimiser has converged; otherwise
  ``d_j = -C_j grad W(y_j)`` and a 1-D line minimisation of
  ``W(y_j + lambda d_j)`` (bracket + parabolic interpolation, 2-4
  measurements, lambda bounded so that the step stays in the box and below
  ``max_step``). After the first line minimisation of a pass the metric is
  updated by Eqs. 22-25; after the second (j = 2) the pass ends,
  x_{k+1} = y_3, k -> k + 1, j -> 1.
* Reinitialisation step: ``C = I`` (scaled) and continue. In this
  implementation a converged optimiser HOLDS its best pattern (state
  ``CONVERGED``) instead of re-probing every cycle; every
  ``recheck_interval`` cycles (or at once when the median of the held
  energies drifts up) it measures a central gradient at the held point
  (``RECHECK``, 2 or 4 probes of +-``fd_step``) and restarts with ``C = I``
  only if that gradient is significant (above epsilon and above the FD noise
  estimated from the held measurements). Rechecks that gain nothing double
  the interval (back-off up to ``recheck_interval_max``). That is
  ``hold_detection="periodic"``; the default ``"cusum"`` rechecks only when
  a CUSUM on the held energy detects a rise of its level.

Convergence (any of): projected |grad| < ``epsilon``; |grad| * fd_step <
``epsilon_rel`` * best_W; |grad| within ``noise_sigmas`` of its FD noise; a
pass moved less than ``step_tol``; a steepest-descent line search found no
better point twice (the second time with a re-measured, averaged gradient;
with forward differences the second try measures the opposite probes, i.e.
upgrades to a central gradient).

Deviations from the paper, and why:

* Eq. 22 is printed with the denominator ``p^T p``; the DFP update of
  ref. [7] uses ``p^T q``, which gives the secant condition
  ``C_{j+1} q_j = p_j`` and hence ``C -> H^-1`` on a quadratic. (In 2-D the
  printed form still yields conjugate directions, so the one-pass property
  survives, but C does not become the inverse Hessian and lambda = 1 is not
  the Newton step.) :func:`dfp_update` implements the DFP form; the update
  is skipped when ``p^T q <= 0`` so ``C`` stays positive definite.
* ``C_1 = c0 I``: at (pre/re)initialisation ``c0 = initial_step / |grad|``
  so the first trial step has length ``initial_step`` units; before the
  first update of a pass ``c0 I`` is rescaled by ``p^T q / q^T C q``
  (Shanno-Phua) so that lambda = 1 is about Newton's step afterwards. On a
  quadratic with exact line searches any ``c0 > 0`` gives the same iterates;
  it only sets the trial steps, i.e. the measurement count.
* Step 2 read literally restarts from ``C_1`` at every pass (``C_1`` only
  comes from the (pre/re)initialisation step). By default this
  implementation keeps updating ``C`` across passes (plain DFP; the first
  pass is identical, so the one-pass property is unchanged, and curved
  valleys converge much better); ``DFPConfig.carry_metric = False`` gives
  the literal restart (``c0 = p^T q / q^T q`` of the last step).
* Robustness for a running engine: every step is bounded by ``max_step``
  and the box; a new base point whose energy is a spike (> ``spike_factor``
  x best and above a floor) is taken back (return to the best point, C = I,
  re-measure there; a second high reading there is accepted as a real level
  change); a parabola vertex that measures worse than a measured trial
  point is replaced by that point; a spiked FD probe is measured once more;
  non-finite measurements (misfire, lost acquisition) are ignored and the
  same pattern is asked again.

The object keeps all its state; nothing at module level is mutable. The DFP
core is also available as pure functions (:func:`dfp_update`,
:func:`dfp_direction`, :func:`dfp_minimise`) for analysis and tests.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Protocol, Sequence, TypeAlias

import numpy as np

from .monitor import LevelMonitor, MonitorConfig
#: a point or step in (t_p, t_b): a sequence of floats or a numpy vector
Vector: TypeAlias = "Sequence[float] | np.ndarray"

__all__ = (
    "DFPConfig", "DFPOptimiser", "DFPSnapshot", "DFPTrace", "DFPState",
    "PatternBounds", "SearchMode", "dfp_direction", "dfp_minimise", "dfp_update",
)


# --------------------------------------------------------------------------
# Pure DFP core (Eqs. 21-25)
# --------------------------------------------------------------------------

def dfp_direction(C: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Search direction ``d_j = -C_j grad W(y_j)`` (section 5.1).

    Units: ``C`` [unit^2 / W], ``grad`` [W / unit] -> ``d`` [unit], in
    whatever coordinates the caller works in.
    """
    return -np.asarray(C, float) @ np.asarray(grad, float)


def dfp_update(C: np.ndarray, p: np.ndarray, q: np.ndarray,
               curvature_tol: float = 1e-12) -> tuple[np.ndarray, bool]:
    """DFP update of the inverse-Hessian estimate, Eqs. 22-25.

    ``C_{j+1} = C_j + p p^T / (p^T q) - K_j`` with the Davidon correction
    ``K_j = C_j q q^T C_j / (q^T C_j q)`` (Eq. 23), ``p_j = y_{j+1} - y_j``
    (Eq. 24) and ``q_j = grad W(y_{j+1}) - grad W(y_j)`` (Eq. 25).

    The paper prints ``p^T p`` in the denominator of Eq. 22; the DFP method it
    cites uses ``p^T q``, which makes ``C_{j+1} q_j = p_j`` (secant
    condition), so that after n exact line minimisations on a quadratic
    ``C = H^-1`` and the iterate is the minimum.

    Returns ``(C_new, updated)``. When the curvature
    ``p^T q <= curvature_tol |p||q|`` (noise, non-convex region) the update
    is skipped and ``C`` returned unchanged, which keeps it positive
    definite.
    """
    C = np.asarray(C, float)
    p = np.asarray(p, float)
    q = np.asarray(q, float)
    pq = float(p @ q)
    Cq = C @ q
    qCq = float(q @ Cq)
    scale = float(np.linalg.norm(p) * np.linalg.norm(q))
    if not (pq > curvature_tol * scale and qCq > 0.0 and math.isfinite(pq)):
        return C.copy(), False
    C_new = C + np.outer(p, p) / pq - np.outer(Cq, Cq) / qCq
    return 0.5 * (C_new + C_new.T), True


def same_array(a, b) -> bool:
    """``same_array(a, b)`` (same shape, equal elements, NaN unequal)
    without its per-call cost, which dominated the optimisers' checks on
    their two-element points. Two ndarrays are compared as Python lists
    (fresh float objects, so NaN stays unequal); anything else goes to numpy."""
    if type(a) is np.ndarray and type(b) is np.ndarray:
        return a.shape == b.shape and a.tolist() == b.tolist()
    return bool(same_array(a, b))


@dataclass(frozen=True)
class DFPTrace:
    """Result of :func:`dfp_minimise`: the points ``y_j`` and matrices ``C_j``
    of every line minimisation, in the caller's coordinates."""

    points: tuple[np.ndarray, ...]
    metrics: tuple[np.ndarray, ...]
    passes: int

    @property
    def y(self) -> np.ndarray:
        """Last point."""
        return self.points[-1]


def dfp_minimise(grad: Callable[[np.ndarray], np.ndarray],
                 line_min: Callable[[np.ndarray, np.ndarray], float],
                 y0: Vector, C0: np.ndarray | None = None,
                 n_passes: int = 1, epsilon: float = 0.0) -> DFPTrace:
    """The paper's section 5.2 algorithm with a supplied line minimiser.

    ``grad(y)`` returns grad W, ``line_min(y, d)`` returns the optimal
    ``lambda*`` of ``W(y + lambda d)``. Each pass is n = len(y0) line
    minimisations; after each but the last the metric is updated (Eq. 22),
    after the last ``x_{k+1} = y_{n+1}`` and ``C`` restarts from ``C0``
    (default ``I``). Stops early when ``|grad| < epsilon``. Pure function:
    no state is kept.
    """
    y = np.asarray(y0, float).copy()
    n = y.size
    C_init = np.eye(n) if C0 is None else np.asarray(C0, float)
    points = [y.copy()]
    metrics = [C_init.copy()]
    passes = 0
    for _ in range(n_passes):
        C = C_init.copy()
        g = np.asarray(grad(y), float)
        for j in range(n):
            if np.linalg.norm(g) < epsilon:
                return DFPTrace(tuple(points), tuple(metrics), passes)
            d = dfp_direction(C, g)
            lam = float(line_min(y, d))
            y_new = y + lam * d
            g_new = np.asarray(grad(y_new), float)
            if j < n - 1:
                C, _ = dfp_update(C, y_new - y, g_new - g)
            y, g = y_new, g_new
            points.append(y.copy())
            metrics.append(C.copy())
        passes += 1
    return DFPTrace(tuple(points), tuple(metrics), passes)


# --------------------------------------------------------------------------
# Configuration, bounds, enums
# --------------------------------------------------------------------------

class DFPState(Enum):
    """What the optimiser is doing in the cycle it asks for (its own phases;
    the state the ECU reports is :class:`cng_contract.enums.OptimiserState`).

    Reported on the bus (DBC value table OptState) as: PRE_INIT ->
    pre_init, GRADIENT -> gradient, LINE_SEARCH -> line_search, CONVERGED ->
    converged, RECHECK -> reinit (the paper's reinitialisation step: probing
    at the held point, then C = I); the ECU reports one_d for the active
    states while :class:`SearchMode` is ONE_D.
    """

    PRE_INIT = "pre_init"        #: reset done, nothing asked yet (section 5.2 step 1)
    GRADIENT = "gradient"        #: measuring the base point and the FD probes
    LINE_SEARCH = "line_search"  #: measuring trial points along d_j
    CONVERGED = "converged"      #: holding the best pattern (reinitialisation step)
    RECHECK = "recheck"          #: FD probes around the held best pattern


class SearchMode(Enum):
    """Which coordinates are optimised (section 5.2, last paragraph)."""

    TWO_D = "2d"   #: position t_p and width t_b
    ONE_D = "1d"   #: position t_p only, width held fixed (after warm-up)


class _Bounds(Protocol):
    @property
    def lo(self) -> Sequence[float]: ...
    @property
    def hi(self) -> Sequence[float]: ...


def _median(values) -> float:
    """``float(np.median(values))`` of a few floats (the middle value or the
    mean of the two middle ones; NaN if one is NaN) without numpy's
    per-call cost, which dominated the hold step."""
    s = sorted(values)
    if any(v != v for v in s):
        return math.nan
    n = len(s)
    m = n // 2
    return float(s[m]) if n % 2 else (s[m - 1] + s[m]) / 2


@dataclass(frozen=True)
class PatternBounds:
    """Box ``lo <= [t_p, t_b] <= hi`` [s] for one brake pulse.

    Supplied by the caller (the ECU derives it from the injection window, so
    that the pulse stays inside the window, widths are not negative and the
    pulse does not overlap the main-pulse edges). Any object with ``lo`` and
    ``hi`` sequences works as bounds (duck typing); this is the reference one.
    """

    lo: tuple[float, float]
    hi: tuple[float, float]

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, float)
        hi = np.asarray(self.hi, float)
        if lo.shape != (2,) or hi.shape != (2,):
            raise ValueError("bounds need two values each: [t_p, t_b] in s")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("bounds must be finite")
        if np.any(hi < lo):
            raise ValueError(f"bounds hi {tuple(hi)} below lo {tuple(lo)}")


@dataclass(frozen=True)
class DFPConfig:
    """Tuning of one DFP optimiser. Lengths are in scaled units (1 unit =
    ``scale_s`` seconds), energies in the units of the measured W.

    Sources: the structure is the paper's (section 5.2); the numbers are
    engineering assumptions for a 25 Hz engine cycle (Fig. 11) and a
    t_p/t_b resolution of some microseconds, to be tuned on the plant.

    * ``scale_s`` [s per unit], per coordinate (t_p, t_b): 10 us. Assumption:
      the paper's first step moved t_p by ~100 us (section 6), i.e. ~10 units.
    * ``fd_scheme``: ``"central"`` (2 probes per coordinate, no O(h) bias,
      noise on the gradient sigma/(sqrt(2) h)) or ``"forward"`` (1 probe per
      coordinate, bias h/2 * W''). Central is the default because a
      biased gradient never falls below epsilon at the minimum.
    * ``fd_step`` [unit]: finite-difference step. Must be large enough that
      the energy difference over it exceeds the measurement noise
      (roughly ``h >~ sqrt(sigma / |W''|)``) and small against the width of
      the convex basin. Assumption: 1 unit = 10 us.
    * ``initial_step`` [unit]: length of the first trial step after a
      (pre/re)initialisation (sets ``C = c0 I``). Assumption: 2 units.
    * ``recheck_step`` [unit]: the same after a reinitialisation from the
      converged hold (small: the optimiser is near the optimum).
    * ``max_step`` [unit]: upper bound on one line-minimisation step, so one
      bad gradient cannot throw the pulse far. Paper section 6: ~100 us.
    * ``max_line_evals``: measurements per line minimisation (>= 2).
    * ``expand``: bracket growth factor along d.
    * ``min_line_step`` [unit]: the line search gives up (lambda* = 0) below
      this step length (default 0.1 unit = 1 us, about the pulse timing
      resolution; below it differences drown in noise).
    * ``epsilon`` [W/unit]: the paper's termination scalar on the norm of the
      (bound-projected) gradient. Its useful value depends on the units of
      W, so the default (1e-9) only catches an exactly flat gradient and the
      unit-free tests below do the work.
    * ``epsilon_rel`` [1]: also converged when ``|grad| * fd_step <
      epsilon_rel * best_W`` (the next FD step would change W by less than
      this fraction), which makes the test independent of the units of W.
    * ``step_tol`` [unit]: converged when a whole pass moved less than this.
    * ``carry_metric``: keep updating C across passes (plain DFP, the
      default: on curved valleys the restarted steepest-descent step of each
      pass stalls) instead of restarting ``C = c0 I`` every n line
      minimisations (False; the paper's literal step 2).
    * ``spike_factor`` [1], ``spike_floor`` [W], ``spike_floor_rel`` [1]: a
      measurement is a spike when ``W > spike_factor * best_W`` and ``W >
      floor``, ``floor = max(spike_floor, spike_floor_rel * W_start)`` with
      ``W_start`` the first energy measured after the last reset (without a
      floor, every reading near a perfect optimum W ~ 0 would be a "spike").
      A new base point that is a spike is taken back; a spiked FD probe is
      measured again once. Set ``spike_floor`` to a few noise standard
      deviations when the noise level is known.
    * ``recheck_interval`` [cycles]: in the converged hold, re-measure the
      gradient at the held point every this many cycles.
    * ``recheck_factor`` [1]: in a recheck, restart only when the gradient
      exceeds ``recheck_factor`` times the epsilon threshold (hysteresis).
    * ``noise_sigma`` [W]: prior standard deviation of one W measurement
      (0 = unknown). The optimiser also estimates it from the repeated
      measurements of the held pattern (:meth:`DFPOptimiser.noise_estimate`).
    * ``noise_sigmas`` [1]: a gradient whose norm is below this many
      standard deviations of its FD noise (``sigma sqrt(n/2) / h`` central,
      ``sigma sqrt(2n) / h`` forward) counts as zero: converged, and no
      restart from the hold.
    * ``confirm_failure``: a line search along steepest descent that finds
      nothing better is repeated once with a re-measured gradient (averaged
      with the first) before the optimiser declares convergence; with
      forward differences the repetition measures the opposite probes
      instead (central gradient, no h/2 W'' bias).
    * ``recheck_backoff`` [1], ``recheck_interval_max`` [cycles],
      ``min_gain_rel`` [1]: a recheck that does not lower best_W by at least
      ``min_gain_rel`` multiplies the interval by ``recheck_backoff`` (up to
      the maximum); a recheck that gains, or a drift, resets it. A
      converged optimiser near the noise floor thus probes ever more rarely.
    * ``drift_factor`` [1], ``hold_window`` [cycles]: recheck at once when
      the median of the last ``hold_window`` held energies exceeds
      ``drift_factor * W_at_convergence + max(spike_floor, noise_sigmas *
      sigma)`` (the median ignores a single spike).
    * ``best_smoothing`` [1]: repeated measurements of the best point are
      averaged exponentially with this weight, so one lucky low reading does
      not stay "best" for ever.
    * ``fd_adaptive``, ``fd_step_range`` [1]: size each coordinate's
      finite-difference step from the curvature ``W''`` its last central
      difference measured and the measured noise ``sigma``,
      ``h = 2 sqrt(sigma / W'')`` (the energy change over the step,
      ``W'' h^2 / 2``, is then twice the noise: smaller steps measure
      noise, larger ones cost energy and bias), kept within
      ``fd_step_range`` times ``fd_step``; ``fd_step`` while either is
      unknown. The step and the noise estimate carry over a reset (they
      belong to the measurement chain and the landscape's shape, not to one
      operating point).
    * ``hold_detection``: ``"cusum"`` (default): the hold never probes on a
      timer; a CUSUM on log W against the held level
      (:class:`~ecu_emulator.controller.monitor.LevelMonitor`, tuned by
      ``monitor``) starts a recheck only when the level rose, or when the
      level it learnt over its first measurements exceeds ``drift_factor``
      times the energy at convergence, plus once per convergence when that
      level is learnt (a confirmation: a convergence judged on a spiked
      reading is caught there). A probe at the optimum costs energy and,
      without a change, gains nothing.
      ``"periodic"``: the rechecks every ``recheck_interval`` cycles with
      back-off and the median drift test (``drift_factor``,
      ``hold_window``) described above.
    * ``hold_confirm``: with ``"cusum"``, the one central-gradient check at
      the level the hold learnt first (True); False holds without it.
    * ``fd_up_fraction`` [1], per coordinate: the probe in the + direction
      is this fraction of the - one (a landscape with a cliff on one side:
      probe it less far; the three-point gradient takes unequal steps).
    * ``up_fraction`` [1], per coordinate: a line-search step moves the
      coordinate up by at most this fraction of ``max_step`` (down by up
      to ``max_step``).
    * ``noise_rel`` [1]: a prior of the noise relative to the level, the
      standard deviation at least ``noise_rel * best_W``. Where the noise grows
      with the energy (ripple, cliff hits), a fixed ``noise_sigma`` is too
      small above the optimum and too large at it.
    * ``accept_sigmas`` [1]: a point other than the best becomes the best
      only when it measured more than this many noise standard deviations
      lower (:meth:`DFPOptimiser.noise_estimate`). The start pattern (the
      table's) is the incumbent: moves that gain less than the noise are
      not kept, and the hold returns to it.
    * ``hold_offset`` [unit], per coordinate: a search that moved from
      where it started holds this far from its best measured point (a
      landscape whose expected minimum lies beside the minimum of single
      readings, e.g. before a cliff that the ripple makes some cycles
      hit); the level is learnt there again. A search that did not move
      holds where it is, so repeated convergences do not walk away.
    * ``cliff_accept_sigmas`` [1] (None: ``accept_sigmas``): the incumbent
      margin of a point that lies further up than the best on a cliff-side
      coordinate (one whose ``fd_up_fraction`` or ``up_fraction`` is below
      1): a move toward the cliff is kept only at this stricter margin.
    * ``cliff_reach_from_best``: the cliff-side + probe and line-search
      step are measured from the incumbent, not from the running base: they
      never reach past the best point plus their short reach (a base that
      moved up on a lucky reading would otherwise carry the next probe
      onto the cliff).

    Always on: a base reading above ``spike_factor`` times every one of its
    probes (and above the spike floor) is measured once more before the
    gradient is formed (the first event after an operating-point change,
    fired before the new onsets were known, read 10-2000x the level and
    its slope flung the first line search to ``max_step``).
    """

    scale_s: tuple[float, float] = (10e-6, 10e-6)
    fd_scheme: str = "central"
    fd_step: float = 1.0
    initial_step: float = 2.0
    recheck_step: float = 1.0
    max_step: float = 10.0
    max_line_evals: int = 4
    expand: float = 2.0
    min_line_step: float = 0.1
    epsilon: float = 1e-9
    epsilon_rel: float = 0.01
    step_tol: float = 0.05
    carry_metric: bool = True
    spike_factor: float = 3.0
    spike_floor: float = 0.0
    spike_floor_rel: float = 0.1
    recheck_interval: int = 25
    recheck_factor: float = 2.0
    recheck_backoff: float = 2.0
    recheck_interval_max: int = 400
    min_gain_rel: float = 0.02
    noise_sigma: float = 0.0
    noise_sigmas: float = 3.0
    confirm_failure: bool = True
    drift_factor: float = 1.5
    hold_window: int = 3
    best_smoothing: float = 0.3
    hold_detection: str = "cusum"
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    fd_adaptive: bool = True
    fd_step_range: tuple[float, float] = (0.5, 2.0)
    fd_up_fraction: tuple[float, float] = (1.0, 1.0)
    up_fraction: tuple[float, float] = (1.0, 1.0)
    noise_rel: float = 0.0
    accept_sigmas: float = 0.0
    hold_confirm: bool = True
    hold_offset: tuple[float, float] = (0.0, 0.0)
    cliff_accept_sigmas: float | None = None
    cliff_reach_from_best: bool = False

    def __post_init__(self) -> None:
        if len(self.scale_s) != 2 or min(self.scale_s) <= 0:
            raise ValueError("scale_s needs two positive values [s per unit]")
        if self.fd_scheme not in ("central", "forward"):
            raise ValueError(f"fd_scheme must be 'central' or 'forward', not {self.fd_scheme!r}")
        for name in ("fd_step", "initial_step", "recheck_step", "max_step", "expand",
                     "min_line_step", "spike_factor", "drift_factor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.expand <= 1.0:
            raise ValueError("expand must be > 1")
        if self.max_line_evals < 2:
            raise ValueError("max_line_evals must be >= 2")
        if self.recheck_backoff < 1 or self.recheck_interval_max < self.recheck_interval:
            raise ValueError("recheck_backoff must be >= 1 and recheck_interval_max >= recheck_interval")
        if self.recheck_interval < 1 or self.hold_window < 1:
            raise ValueError("recheck_interval and hold_window must be >= 1")
        if not 0.0 < self.best_smoothing <= 1.0:
            raise ValueError("best_smoothing must be in (0, 1]")
        if not all(0.0 < f <= 1.0 for f in (*self.fd_up_fraction, *self.up_fraction)):
            raise ValueError("fd_up_fraction and up_fraction must be in (0, 1]")
        if self.noise_rel < 0 or self.accept_sigmas < 0:
            raise ValueError("noise_rel and accept_sigmas must be >= 0")
        if self.cliff_accept_sigmas is not None and self.cliff_accept_sigmas < 0:
            raise ValueError("cliff_accept_sigmas must be >= 0 (or None)")
        if self.hold_detection not in ("cusum", "periodic"):
            raise ValueError(f"hold_detection must be 'cusum' or 'periodic', "
                             f"not {self.hold_detection!r}")


@dataclass(frozen=True)
class DFPSnapshot:
    """Read-only view of an optimiser for reports and logs. Times in s,
    gradient in W per scaled unit, C in scaled units (unit^2/W).
    ``next_y`` is the pattern the next ``ask`` returns, ``y_j`` the current
    base point of the optimisation step (section 5.2), ``iteration`` the
    completed line minimisations and ``passes`` the completed passes."""

    state: DFPState
    mode: SearchMode
    next_y: tuple[float, float]
    y_j: tuple[float, float]
    best_y: tuple[float, float]
    best_W: float
    last_W: float
    grad: tuple[float, float]
    grad_norm: float
    C: tuple[tuple[float, ...], ...]
    k: int
    j: int
    iteration: int
    passes: int
    n_measurements: int
    n_invalid: int
    n_takebacks: int
    n_probe_repeats: int
    n_reinit: int
    n_converged: int
    n_update_skips: int
    n_clipped: int
    n_stale: int
    noise_sigma: float
    fd_step: tuple[float, float] = (0.0, 0.0)   #: FD step per coordinate [unit] (0: none)

    def as_dict(self) -> dict:
        """Plain-type dict (enums by value), e.g. for JSON reports."""
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        d["state"] = self.state.value
        d["mode"] = self.mode.value
        return d


# --------------------------------------------------------------------------
# Line search (bracket + parabolic interpolation), an explicit small machine
# --------------------------------------------------------------------------

def _parabola_vertex(a: float, fa: float, b: float, fb: float,
                     c: float, fc: float) -> float | None:
    """Abscissa of the vertex of the parabola through three points, or None
    when they are (nearly) collinear or the parabola opens downwards."""
    den = (b - a) * (fb - fc) - (b - c) * (fb - fa)
    # Convexity: positive second divided difference.
    curv = ((fc - fb) / (c - b) - (fb - fa) / (b - a)) / (c - a)
    if not (curv > 0.0) or den == 0.0:
        return None
    num = (b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)
    v = b - 0.5 * num / den
    return v if math.isfinite(v) else None


class _LineSearch:
    """1-D minimisation of ``phi(lambda) = W(z + lambda d)``, lambda in
    ``[0, lam_max]``, from ``phi(0) = f0`` and the slope ``phi'(0)``.

    Trial ``lam_trial`` first (at least ``lam_min``); while the best point
    is the farthest one the bracket grows (parabolic extrapolation, kept
    within 1.5x..expand^2 x, up to ``lam_max``); while no trial beats ``f0``
    it contracts (safeguarded quadratic from f0, slope, f(lambda)) down to
    ``lam_min``, below which it fails (lambda* = 0).
    A bracket a < b < c with f(b) <= f(a), f(c) ends in the parabolic
    vertex (clipped to [a, c]). The result may be a point not yet measured.
    """

    def __init__(self, f0: float, slope0: float, lam_trial: float, lam_max: float,
                 lam_min: float, max_evals: int, expand: float) -> None:
        self.pts: list[tuple[float, float]] = [(0.0, f0)]
        self.slope0 = slope0
        self.lam_max = lam_max
        self.lam_min = lam_min
        self.max_evals = max_evals
        self.expand = expand
        self.evals = 0
        self.done = False
        self.lam_star = 0.0
        self.f_star: float | None = f0   # None: the result is not measured yet
        # A trial shorter than the resolution is lengthened to it (a small
        # quasi-Newton step says little when C is still inaccurate); only a
        # box that leaves no room ends the search at once.
        self.lam_next = min(max(lam_trial, lam_min), lam_max)
        if self.lam_next < lam_min:
            self.done = True

    def smallest_tried(self) -> float:
        """Smallest lambda > 0 measured (0 if none)."""
        return min((lm for lm, _ in self.pts if lm > 0), default=0.0)

    def best_measured(self) -> tuple[float, float]:
        """(lambda, f) of the lowest measured point, including lambda = 0."""
        return min(self.pts, key=lambda t: t[1])

    def _finish(self, lam: float, f: float | None) -> None:
        self.done = True
        self.lam_star = lam
        self.f_star = f
        if f is None:
            for lm, fm in self.pts:   # exactly a measured point: reuse it
                if abs(lm - lam) <= 1e-12 * max(1.0, abs(lam)):
                    self.f_star = fm
                    self.lam_star = lm
                    break

    def record(self, lam: float, f: float) -> None:
        self.pts.append((lam, f))
        self.pts.sort(key=lambda t: t[0])
        self.evals += 1
        lams = [t[0] for t in self.pts]
        fs = [t[1] for t in self.pts]
        ib = int(np.argmin(fs))
        last = len(self.pts) - 1
        left = self.max_evals - self.evals
        if 0 < ib < last:                                   # bracketed
            v = _parabola_vertex(lams[ib - 1], fs[ib - 1], lams[ib], fs[ib],
                                 lams[ib + 1], fs[ib + 1])
            if v is None:
                self._finish(lams[ib], fs[ib])
            else:
                self._finish(min(max(v, lams[ib - 1]), lams[ib + 1]), None)
            return
        if ib == 0:                                          # nothing beats f0
            ls = lams[1]
            a = (fs[1] - fs[0] - self.slope0 * ls) / (ls * ls)
            lq = -self.slope0 / (2.0 * a) if (a > 0 and self.slope0 < 0) else 0.5 * ls
            lq = min(max(lq, 0.05 * ls), 0.5 * ls)
            if left <= 0 or lq < self.lam_min:
                self._finish(0.0, fs[0])
            else:
                self.lam_next = lq
            return
        # ib == last: still descending at the farthest point.
        if lams[last] >= self.lam_max * (1.0 - 1e-12):
            self._finish(lams[last], fs[last])               # step bound reached
            return
        if left > 0:
            # Extrapolate the minimum (parabola through the last three points,
            # or f0, slope and the first point), kept between 1.5x and
            # expand^2 x the farthest point so noise cannot stall or fling it.
            if len(self.pts) >= 3:
                v = _parabola_vertex(lams[-3], fs[-3], lams[-2], fs[-2], lams[-1], fs[-1])
            else:
                l1 = lams[1]
                a = (fs[1] - fs[0] - self.slope0 * l1) / (l1 * l1)
                v = -self.slope0 / (2.0 * a) if (a > 0 and self.slope0 < 0) else None
            lo, hi = 1.5 * lams[last], self.expand ** 2 * lams[last]
            nxt = self.expand * lams[last] if v is None else min(max(v, lo), hi)
            self.lam_next = min(nxt, self.lam_max)
            return
        v = None
        if len(self.pts) >= 3:
            v = _parabola_vertex(lams[-3], fs[-3], lams[-2], fs[-2], lams[-1], fs[-1])
        if v is None:
            self._finish(lams[last], fs[last])
        else:
            hi = min(self.expand * lams[last], self.lam_max)
            self._finish(min(max(v, lams[last]), hi), None)


# --------------------------------------------------------------------------
# The ask/tell optimiser
# --------------------------------------------------------------------------

class _Kind(Enum):
    BASE = 0    # the point y_j whose gradient is being measured
    PROBE = 1   # a finite-difference probe around it
    TRIAL = 2   # a line-search trial point
    HOLD = 3    # the held best pattern (converged)


@dataclass
class _Request:
    z: np.ndarray
    kind: _Kind
    index: int = -1   # probe index into the probe plan


@dataclass
class _Probe:
    coord: int
    offset: float      # [unit], signed
    value: float | None = None


def _measured(probe: _Probe) -> float:
    assert probe.value is not None, "gradient from a probe not measured yet"
    return probe.value


def _pair(v: Vector) -> tuple[float, float]:
    return float(v[0]), float(v[1])


class DFPOptimiser:
    """Ask/tell DFP optimiser of one brake pulse ``y = [t_p, t_b]`` [s].

    Parameters
    ----------
    y0 : start pattern [t_p, t_b] in s (from the look-up table, Eqs. 17-18);
        clipped into ``bounds``.
    bounds : box [lo, hi] in s (:class:`PatternBounds` or any object with
        ``lo``/``hi``). Every asked pattern lies inside it.
    config : :class:`DFPConfig`.
    mode : :class:`SearchMode`, TWO_D (paper's 2-D search) or ONE_D
        (t_p only, t_b held); switchable at run time with :meth:`set_mode`.

    Protocol: ``ask()`` returns the pattern for the next engine cycle
    (calling it again before ``tell`` returns the same pattern);
    ``tell(W)`` reports that cycle's bouncing energy. A non-finite W is
    discarded and the same pattern asked again. ``reset``, ``set_mode`` and
    ``set_bounds`` between ``ask`` and ``tell`` drop the pending request; the
    ``tell`` that follows is discarded (counted in ``n_stale``).

    Counters: ``iteration`` counts completed line minimisations (the paper's
    j steps), ``passes`` completed passes of n line minimisations (the
    paper's k - 1), ``n_measurements`` every finite ``tell``.
    """

    def __init__(self, y0: Vector, bounds: _Bounds,
                 config: DFPConfig | None = None,
                 mode: SearchMode = SearchMode.TWO_D) -> None:
        self._cfg = config if config is not None else DFPConfig()
        self._scale = np.asarray(self._cfg.scale_s, float)
        self._mode = SearchMode(mode)
        self._lo, self._hi = self._scaled_box(bounds)
        cfg = self._cfg
        #: coordinates whose + side is the cliff (a shortened probe or step)
        self._cliff = tuple(i for i in range(2)
                            if cfg.fd_up_fraction[i] < 1.0 or cfg.up_fraction[i] < 1.0)
        self.n_measurements = 0
        self.n_invalid = 0
        self.n_takebacks = 0
        self.n_probe_repeats = 0
        self.n_reinit = 0
        self.n_converged = 0
        self.n_update_skips = 0
        self.n_clipped = 0
        self.n_stale = 0
        self._asked = False
        self._stale_pending = False
        self._monitor = LevelMonitor(self._cfg.monitor)
        # the running step's state, set by reset / _restart_at / _start_gradient
        self._state: DFPState
        self._req: _Request
        self._z: np.ndarray
        self._x_k: np.ndarray
        self._f: float | None
        self._C: np.ndarray | None
        self._prev: tuple[np.ndarray, np.ndarray] | None
        self._ls: _LineSearch | None
        self._ls_best: tuple[np.ndarray, float] | None
        self._W_start: float
        self.reset(y0)

    @property
    def _f_base(self) -> float:
        """The measured value at the base point ``_z`` (known once it came in)."""
        assert self._f is not None, "base point not measured yet"
        return self._f

    @property
    def _line_search(self) -> _LineSearch:
        assert self._ls is not None, "no line search running"
        return self._ls

    # ---------------------------------------------------------------- public

    @property
    def config(self) -> DFPConfig:
        """The (immutable) configuration."""
        return self._cfg

    @property
    def state(self) -> DFPState:
        """Current :class:`DFPState`."""
        return self._state

    @property
    def mode(self) -> SearchMode:
        """Current :class:`SearchMode`."""
        return self._mode

    @property
    def iteration(self) -> int:
        """Completed line minimisations since the last :meth:`reset`."""
        return self._iteration

    @property
    def passes(self) -> int:
        """Completed passes (n line minimisations each) since the last reset."""
        return self._passes

    @property
    def best_y(self) -> np.ndarray:
        """Best pattern measured so far [t_p, t_b] in s (a copy)."""
        return self._to_s(self._best_z)

    @property
    def best_W(self) -> float:
        """Energy of :attr:`best_y` (smoothed over its repeated
        measurements); ``inf`` before the first measurement."""
        return self._best_f

    @property
    def bounds(self) -> PatternBounds:
        """Current box in s."""
        return PatternBounds((float(self._lo_s[0]), float(self._lo_s[1])),
                             (float(self._hi_s[0]), float(self._hi_s[1])))

    def ask(self) -> np.ndarray:
        """Pattern ``[t_p, t_b]`` [s] to apply in the next engine cycle.

        Always inside the bounds: the point is clipped into the box (the
        algorithm already plans inside it; the clip guards rounding and a
        start point given outside the box, and ``n_clipped`` counts asks
        where it changed the point).
        """
        if self._state is DFPState.PRE_INIT:
            self._state = DFPState.GRADIENT
        z = self._req.z
        zc = np.minimum(np.maximum(z, self._lo), self._hi)
        if not self._asked and not same_array(zc, z):
            self.n_clipped += 1
        self._req.z = zc
        self._asked = True
        y = zc * self._scale
        # Convert back and clip in seconds too, so rounding of z*scale
        # cannot leave the caller's box.
        return np.minimum(np.maximum(y, self._lo_s), self._hi_s)

    def tell(self, W: float) -> None:
        """Report the bouncing energy ``W`` (Eq. 16) measured with the last
        asked pattern. Raises RuntimeError without a preceding :meth:`ask`."""
        if not self._asked:
            if self._stale_pending:
                self._stale_pending = False
                self.n_stale += 1
                return
            raise RuntimeError("DFPOptimiser.tell() without a preceding ask()")
        W = float(W)
        if not math.isfinite(W):
            self.n_invalid += 1          # ask the same pattern again
            self._asked = False
            return
        self._asked = False
        self.n_measurements += 1
        self._last_f = W
        if not math.isfinite(self._W_start):
            self._W_start = W
        req = self._req
        if self._state in (DFPState.GRADIENT, DFPState.RECHECK):
            self._tell_gradient(req, W)
        elif self._state is DFPState.LINE_SEARCH:
            self._tell_line_search(req, W)
        elif self._state is DFPState.CONVERGED:
            self._tell_hold(req, W)
        else:  # pragma: no cover - PRE_INIT is left by ask()
            raise RuntimeError(f"tell() in state {self._state}")

    def reset(self, y0: Vector, mode: SearchMode | None = None) -> None:
        """Pre-initialisation step (section 5.2): start from ``y0`` [s]
        (clipped into the box), ``C = I`` (scaled), k = j = 1, forget the
        best point. Counters of measurements are kept; iteration/passes
        restart."""
        if mode is not None:
            self._mode = SearchMode(mode)
        z0 = np.asarray(y0, float).reshape(2) / self._scale
        if not np.all(np.isfinite(z0)):
            raise ValueError(f"start pattern {tuple(y0)} is not finite")
        self._best_z = self._clip(z0)
        self._origin = self._best_z.copy()     # where this search started or last held
        self._best_f = math.inf
        self._last_f = math.nan
        self._W_start = math.nan
        # |W_k - W_{k-1}| of consecutive held measurements (same pattern):
        # their median estimates the noise, robust to spikes and level steps.
        # With fd_adaptive they and the FD steps outlive a reset.
        if not (self._cfg.fd_adaptive and hasattr(self, "_noise_diffs")):
            self._noise_diffs: deque[float] = deque(maxlen=64)
            self._fd_h = np.full(2, float(self._cfg.fd_step))
        self._hold_last: float | None = None
        self._iteration = 0
        self._passes = 0
        self._hold_count = 0
        self._hold_window: deque[float] = deque(maxlen=self._cfg.hold_window)
        self._hold_ref = math.inf
        self._hold_confirmed = False
        self._recheck_every = self._cfg.recheck_interval
        self._recheck_ref: float | None = None   # best_W when the running recheck began
        self._g = np.zeros(2)
        self._restart_at(self._best_z, f=None, fresh_step=self._cfg.initial_step)
        self._state = DFPState.PRE_INIT
        # The start point itself counts as clipped if it was outside the box.
        if not same_array(self._best_z, z0):
            self.n_clipped += 1

    def set_mode(self, mode: SearchMode) -> None:
        """Switch between 2-D and 1-D search at run time. The width t_b is
        held at the best pattern's value in 1-D mode; the search restarts
        (C = I) from the best point."""
        mode = SearchMode(mode)
        if mode is self._mode:
            return
        self._mode = mode
        f = self._best_f if math.isfinite(self._best_f) else None
        self._restart_at(self._best_z, f=f, fresh_step=self._cfg.initial_step)

    def set_bounds(self, bounds: _Bounds) -> None:
        """Install a new box (e.g. the injection window changed with engine
        speed). If the best point lies outside it, it is clipped, its energy
        forgotten, and the search restarts there; a pending plan that would
        leave the box restarts from the (clipped) best point."""
        lo, hi = self._scaled_box(bounds)
        if same_array(lo, self._lo) and same_array(hi, self._hi):
            return
        act_old = self._active()
        self._lo, self._hi = lo, hi
        zb = self._clip(self._best_z)
        if not same_array(zb, self._best_z):
            self._best_z = zb
            self._best_f = math.inf
            self._restart_at(zb, f=None, fresh_step=self._cfg.initial_step)
            return
        f = self._best_f if math.isfinite(self._best_f) else None
        if not same_array(act_old, self._active()):
            # A coordinate froze or thawed: C has the wrong size, restart.
            self._restart_at(self._best_z, f=f, fresh_step=self._cfg.initial_step)
            return
        if self._state is DFPState.CONVERGED:
            return
        if not same_array(self._clip(self._req.z), self._req.z) or \
                not same_array(self._clip(self._z), self._z):
            self._restart_at(self._best_z, f=f, fresh_step=self._cfg.initial_step)

    def translate(self, delta_s: Vector, bounds: _Bounds) -> None:
        """The origin of the caller's coordinates moved by ``delta_s`` [s]
        (e.g. the table under the optimiser's offsets learnt a new base
        value): every point the optimiser knows moves by ``-delta_s``, so
        the patterns it asks stay the same in absolute terms, and the new
        ``bounds`` (in the new coordinates) are installed. Nothing else
        changes: state, metric, gradient and measurements stay valid."""
        dz = np.asarray(delta_s, float).reshape(2) / self._scale
        self._best_z = self._best_z - dz
        self._origin = self._origin - dz
        self._z = self._z - dz
        self._x_k = self._x_k - dz
        self._req.z = self._req.z - dz
        if self._prev is not None:
            self._prev = (self._prev[0] - dz, self._prev[1])
        if self._ls_best is not None:
            self._ls_best = (self._ls_best[0] - dz, self._ls_best[1])
        self.set_bounds(bounds)

    def snapshot(self) -> DFPSnapshot:
        """Read-only :class:`DFPSnapshot` of the current state."""
        C = np.zeros((2, 2))
        if self._C is not None:
            act = self._active()
            C[np.ix_(act, act)] = self._C
        g = self._g
        return DFPSnapshot(
            state=self._state, mode=self._mode,
            next_y=_pair(self._to_s(self._clip(self._req.z))),
            y_j=_pair(self._to_s(self._z)),
            best_y=_pair(self.best_y), best_W=self._best_f,
            last_W=self._last_f,
            grad=_pair(g), grad_norm=float(np.linalg.norm(g)),
            C=tuple(tuple(float(v) for v in row) for row in C),
            k=self._k, j=self._j, iteration=self._iteration, passes=self._passes,
            n_measurements=self.n_measurements, n_invalid=self.n_invalid,
            n_takebacks=self.n_takebacks, n_probe_repeats=self.n_probe_repeats,
            n_reinit=self.n_reinit, n_converged=self.n_converged,
            n_update_skips=self.n_update_skips, n_clipped=self.n_clipped,
            n_stale=self.n_stale, noise_sigma=self.noise_estimate(),
            fd_step=(float(self._fd_h[0]), float(self._fd_h[1])))

    # ------------------------------------------------------------- helpers

    def _scaled_box(self, bounds: _Bounds) -> tuple[np.ndarray, np.ndarray]:
        lo_s = np.asarray(bounds.lo, float).reshape(2)
        hi_s = np.asarray(bounds.hi, float).reshape(2)
        if not (np.all(np.isfinite(lo_s)) and np.all(np.isfinite(hi_s))) or np.any(hi_s < lo_s):
            raise ValueError(f"invalid bounds lo={tuple(lo_s)} hi={tuple(hi_s)} [s]")
        self._lo_s, self._hi_s = lo_s, hi_s
        lo = lo_s / self._scale
        hi = hi_s / self._scale
        return lo, hi

    def _to_s(self, z: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(z * self._scale, self._lo_s), self._hi_s)

    def _clip(self, z: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(z, self._lo), self._hi)

    def _active(self) -> np.ndarray:
        """Indices of optimised coordinates: t_p, and t_b in 2-D mode; a
        coordinate whose box is (nearly) a point is frozen."""
        idx = [0] if self._mode is SearchMode.ONE_D else [0, 1]
        width = self._hi - self._lo
        return np.array([i for i in idx if width[i] > 1e-9], dtype=int)

    def _spike_floor(self) -> float:
        w0 = self._W_start if math.isfinite(self._W_start) else 0.0
        return max(self._cfg.spike_floor, self._cfg.spike_floor_rel * w0)

    def _is_spike(self, W: float) -> bool:
        return (math.isfinite(self._best_f) and W > self._cfg.spike_factor * self._best_f
                and W > self._spike_floor())

    def _record_best(self, z: np.ndarray, W: float, force: bool = False) -> None:
        """Track the best point. Probes never become best (they are
        perturbations); repeated measurements of the best point are
        smoothed; ``force`` accepts a confirmed level change."""
        if same_array(z, self._best_z) and math.isfinite(self._best_f):
            if force:
                self._best_f = W
            elif not self._is_spike(W):
                a = self._cfg.best_smoothing
                self._best_f = (1.0 - a) * self._best_f + a * W
        elif self._gains(W, z):
            self._best_z = z.copy()
            self._best_f = W

    def _fresh_C(self, g: np.ndarray, step: float) -> np.ndarray:
        """``C = c0 I`` on the active coordinates, with c0 so that the
        steepest-descent trial step has length ``step`` units."""
        act = self._active()
        gn = float(np.linalg.norm(g[act]))
        c0 = step / gn if gn > 0 else 1.0
        return c0 * np.eye(act.size)

    def _restart_at(self, z: np.ndarray, f: float | None, fresh_step: float,
                    takeback: bool = False) -> None:
        """(Re)start the optimisation step at ``z`` with a fresh metric."""
        self._z = z.copy()
        self._f = f
        self._C = None
        self._C_fresh = True
        self._fresh_step = fresh_step
        self._prev = None
        self._k = 1
        self._j = 1
        self._x_k = z.copy()
        self._ls = None
        self._ls_best = None
        self._base_is_new = False
        self._confirmed_here = False
        self._after_takeback = takeback
        if self._asked:
            self._stale_pending = True
        self._asked = False
        self._start_gradient(DFPState.GRADIENT)

    # ------------------------------------------------------------ gradient

    def _start_gradient(self, state: DFPState) -> None:
        """Plan the base measurement (if its energy is unknown) and the FD
        probes around ``self._z``; the probes stay inside the box (one-sided
        or shortened next to a bound)."""
        self._state = state
        probes: list[_Probe] = []
        for i in self._active():
            h = float(self._fd_h[i])
            reach = h * self._cfg.fd_up_fraction[i]
            up = min(reach, self._cliff_cap(i, reach) - self._z[i])
            dn = min(h, self._z[i] - self._lo[i])
            # A recheck always uses central differences: a forward gradient's
            # h/2 W'' bias would restart a converged optimiser for nothing.
            central = self._cfg.fd_scheme == "central" or state is DFPState.RECHECK
            if central and up >= 0.1 * h and dn >= 0.1 * h:
                pair = [_Probe(i, up), _Probe(i, -dn)]
                # The + side is the risky one when its probe is shortened:
                # probe it last (the first cycles after a reset still carry
                # the operating point's transient).
                probes += pair[::-1] if self._cfg.fd_up_fraction[i] < 1.0 else pair
            elif up >= dn and up > 0:
                probes.append(_Probe(i, up))
            elif dn > 0:
                probes.append(_Probe(i, -dn))
        self._probes = probes
        self._probe_repeated = False
        self._base_repeated = False
        self._upgraded = False
        self._confirm_old: tuple[np.ndarray, float] | None = None
        if self._f is None:
            self._req = _Request(self._z.copy(), _Kind.BASE)
        else:
            self._next_probe()

    def _next_probe(self) -> None:
        for n, pr in enumerate(self._probes):
            if pr.value is None:
                z = self._z.copy()
                z[pr.coord] += pr.offset
                self._req = _Request(z, _Kind.PROBE, n)
                self._probe_repeated = False
                return
        self._finish_gradient()

    def _tell_gradient(self, req: _Request, W: float) -> None:
        if req.kind is _Kind.BASE:
            if self._base_repeated and all(pr.value is not None for pr in self._probes):
                # the re-measure of an outlying base (see _base_outlier)
                self._record_best(req.z, W, force=same_array(req.z, self._best_z))
                self._f = W
                self._finish_gradient()
                return
            if self._after_takeback:
                # Back at the best point: a second high reading there is a real
                # level change (operating point moved), not a spike.
                self._record_best(req.z, W, force=self._is_spike(W))
                self._after_takeback = False
                self._f = self._best_f if same_array(req.z, self._best_z) else W
            elif self._base_is_new and self._is_spike(W):
                self._take_back()
                return
            else:
                self._record_best(req.z, W)
                self._f = W
                if self._base_is_new and self._ls_best is not None and W > self._ls_best[1]:
                    # The parabola's vertex measured worse than a trial point:
                    # continue from that (already measured) trial point.
                    self._z = self._ls_best[0].copy()
                    self._f = self._ls_best[1]
                    self._base_is_new = False
                    self._start_gradient(self._state)
                    return
            self._base_is_new = False
            self._next_probe()
            return
        # PROBE
        if self._is_spike(W) and not self._probe_repeated:
            self.n_probe_repeats += 1
            self._probe_repeated = True     # same request asked again
            return
        self._probes[req.index].value = W
        self._next_probe()

    def _gradient_from_probes(self) -> np.ndarray:
        g = np.zeros(2)
        f0 = self._f_base
        by_coord: dict[int, list[_Probe]] = {}
        for pr in self._probes:
            by_coord.setdefault(pr.coord, []).append(pr)
        for i, prs in by_coord.items():
            if len(prs) == 2:
                prs = sorted(prs, key=lambda pr: -pr.offset)     # (+, -)
            values = [_measured(pr) for pr in prs]
            if len(prs) == 2:
                (hp, fp), (hm, fm) = (prs[0].offset, values[0]), (-prs[1].offset, values[1])
                # Three-point formula for unequal steps (exact on quadratics);
                # equals (f+ - f-) / 2h for equal steps.
                g[i] = (hm * hm * (fp - f0) + hp * hp * (f0 - fm)) / (hp * hm * (hp + hm))
                self._adapt_fd_step(i, 2.0 * (hm * (fp - f0) + hp * (fm - f0)) /
                                    (hp * hm * (hp + hm)))
            else:
                g[i] = (values[0] - f0) / prs[0].offset
        return g

    def _adapt_fd_step(self, i: int, curvature: float) -> None:
        """Next FD step of coordinate ``i`` from its measured curvature
        [W/unit^2] and the noise (see DFPConfig.fd_adaptive)."""
        cfg = self._cfg
        sigma = self.noise_estimate()
        if not cfg.fd_adaptive or not (sigma > 0 and curvature > 0 and math.isfinite(curvature)):
            return
        lo, hi = cfg.fd_step_range
        h = 2.0 * math.sqrt(sigma / curvature)
        self._fd_h[i] = min(max(h, lo * cfg.fd_step), hi * cfg.fd_step)

    def _projected(self, g: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Gradient with components zeroed where descent would leave the box."""
        gp = g.copy()
        tol = 1e-9
        for i in range(2):
            if (z[i] <= self._lo[i] + tol and gp[i] > 0) or (z[i] >= self._hi[i] - tol and gp[i] < 0):
                gp[i] = 0.0
        mask = np.zeros(2, bool)
        mask[self._active()] = True
        gp[~mask] = 0.0
        return gp

    def noise_estimate(self) -> float:
        """Standard deviation of one W measurement [W]: the larger of the
        configured prior and the estimate from the held pattern's repeated
        measurements, ``median |W_k - W_(k-1)| / (0.6745 sqrt 2)`` over the
        last 64 differences (0 while fewer than 5 are known), and
        ``noise_rel * best_W``."""
        cfg = self._cfg
        est = 0.0
        if len(self._noise_diffs) >= 5:
            est = _median(self._noise_diffs) / (0.6745 * math.sqrt(2.0))
        rel = cfg.noise_rel * self._best_f if math.isfinite(self._best_f) else 0.0
        return max(cfg.noise_sigma, est, rel)

    def _small_gradient(self, g: np.ndarray, factor: float = 1.0) -> bool:
        """Termination test of step 2: |grad| < epsilon (scaled by
        ``factor``), or below ``epsilon_rel`` of best_W per FD step, or
        indistinguishable from the FD noise."""
        cfg = self._cfg
        gn = float(np.linalg.norm(self._projected(g, self._z)))
        if gn < factor * cfg.epsilon:
            return True
        h = float(np.mean(self._fd_h[self._active()])) if self._active().size else cfg.fd_step
        if (math.isfinite(self._best_f) and cfg.epsilon_rel > 0 and
                gn * h < factor * cfg.epsilon_rel * self._best_f):
            return True
        n_act = max(self._active().size, 1)
        sigma = self.noise_estimate()
        central = cfg.fd_scheme == "central" or self._state is DFPState.RECHECK
        per = math.sqrt(n_act / 2.0) if central else math.sqrt(2.0 * n_act)
        return sigma > 0 and gn < cfg.noise_sigmas * sigma * per / h

    def _base_outlier(self) -> bool:
        """The base reading is a spike against every one of its probes (the
        first event after an operating-point change fired before the new
        onsets were known, a misfire): a gradient from it points anywhere
        and its slope flings the line search to ``max_step``. Measured once
        more (once per gradient), the second reading replaces it."""
        if self._base_repeated or not self._probes:
            return False
        low = max(_measured(pr) for pr in self._probes)
        f0 = self._f_base
        return f0 > self._cfg.spike_factor * low and f0 > self._spike_floor()

    def _finish_gradient(self) -> None:
        if self._base_outlier():
            self._base_repeated = True
            self.n_probe_repeats += 1
            self._req = _Request(self._z.copy(), _Kind.BASE)
            return
        g = self._gradient_from_probes()
        if self._confirm_old is not None:
            g_old, f_old = self._confirm_old
            g = 0.5 * (g + g_old)
            self._f = 0.5 * (self._f_base + f_old)
            self._confirm_old = None
        self._g = g
        act = self._active()
        if self._state is DFPState.RECHECK:
            if self._small_gradient(g, self._cfg.recheck_factor) or act.size == 0:
                self._enter_hold(keep_ref=True)
                return
            # Reinitialisation step (section 5.2 step 3): C = I, k = j = 1.
            self.n_reinit += 1
            self._C = self._fresh_C(g, self._cfg.recheck_step)
            self._C_fresh = True
            self._prev = None
            self._k = self._j = 1
            self._x_k = self._z.copy()
            self._confirmed_here = True      # the recheck was the confirmation
            self._start_line_search()
            return
        if self._prev is not None and act.size:
            z_old, g_old = self._prev
            p = (self._z - z_old)[act]
            q = (g - g_old)[act]
            if self._j == 1 and not self._cfg.carry_metric:
                # New pass: restart C = c0 I, c0 = inverse curvature of the last step.
                pq, qq = float(p @ q), float(q @ q)
                if pq > 0 and qq > 0:
                    self._C = (pq / qq) * np.eye(act.size)
                else:
                    self._C = self._fresh_C(g, self._cfg.initial_step)
                self._C_fresh = True
            elif self._C is not None:
                if self._C_fresh:
                    # C is still c0 I: rescale it to the curvature just seen
                    # along p (Shanno-Phua) before the first update, so that
                    # the next trial step lambda = 1 is about Newton's.
                    qCq = float(q @ self._C @ q)
                    if float(p @ q) > 0 and qCq > 0:
                        self._C = self._C * (float(p @ q) / qCq)
                self._C, ok = dfp_update(self._C, p, q)
                if ok:
                    self._C_fresh = False
                else:
                    self.n_update_skips += 1
        self._prev = None
        if act.size == 0 or self._small_gradient(g):
            self._enter_hold()
            return
        if self._C is None:
            self._C = self._fresh_C(g, self._fresh_step)
            self._C_fresh = True
        self._start_line_search()

    # --------------------------------------------------------- line search

    def _start_line_search(self) -> None:
        act = self._active()
        g = self._g
        gp = self._projected(g, self._z)
        d = np.zeros(2)
        assert self._C is not None, "a line search starts from a metric"
        d[act] = dfp_direction(self._C, g[act])
        d = self._project_direction(d)
        if not float(gp @ d) < 0.0:
            # Not a descent direction (bound projection or a degraded C):
            # fall back to projected steepest descent with a fresh metric.
            self._C = self._fresh_C(gp, self._fresh_step)
            self._C_fresh = True
            d = np.zeros(2)
            d[act] = dfp_direction(self._C, gp[act])
            d = self._project_direction(d)
        dn = float(np.linalg.norm(d))
        if dn == 0.0 or not float(gp @ d) < 0.0:
            self._enter_hold()
            return
        lam_max = self._cfg.max_step / dn
        for i in range(2):
            if d[i] > 0:
                reach = self._cfg.up_fraction[i] * self._cfg.max_step
                lam_max = min(lam_max, (self._cliff_cap(i, reach) - self._z[i]) / d[i],
                              reach / d[i])
            elif d[i] < 0:
                lam_max = min(lam_max, (self._lo[i] - self._z[i]) / d[i])
        self._d = d
        self._ls = _LineSearch(f0=self._f_base, slope0=float(g @ d), lam_trial=1.0,
                               lam_max=max(lam_max, 0.0),
                               lam_min=self._cfg.min_line_step / dn,
                               max_evals=self._cfg.max_line_evals, expand=self._cfg.expand)
        self._state = DFPState.LINE_SEARCH
        if self._ls.done:
            self._finish_line_search()
        else:
            self._request_trial()

    def _project_direction(self, d: np.ndarray) -> np.ndarray:
        tol = 1e-9
        d = d.copy()
        for i in range(2):
            hi = self._cliff_cap(i, self._cfg.up_fraction[i] * self._cfg.max_step)
            if (self._z[i] <= self._lo[i] + tol and d[i] < 0) or \
                    (self._z[i] >= hi - tol and d[i] > 0):
                d[i] = 0.0
        return d

    def _request_trial(self) -> None:
        z = self._clip(self._z + self._line_search.lam_next * self._d)
        self._req = _Request(z, _Kind.TRIAL)

    def _tell_line_search(self, req: _Request, W: float) -> None:
        self._record_best(req.z, W)
        ls = self._line_search
        ls.record(ls.lam_next, W)
        if ls.done:
            self._finish_line_search()
        else:
            self._request_trial()

    def _finish_line_search(self) -> None:
        ls = self._line_search
        if ls.lam_star <= 0.0:
            if not self._C_fresh:
                # The quasi-Newton direction failed: restart the metric here
                # and search along steepest descent (gradient still valid),
                # with a first step no longer than the shortest one that
                # just failed.
                tried = ls.smallest_tried() * float(np.linalg.norm(self._d))
                step = self._fresh_step if tried <= 0 else \
                    max(min(self._fresh_step, tried), 2.0 * self._cfg.min_line_step)
                self._C = self._fresh_C(self._g, step)
                self._C_fresh = True
                self._prev = None
                self._j = 1
                self._start_line_search()
                return
            if self._upgrade_to_central() or self._confirm():
                return
            # Steepest descent cannot improve: converged (at the noise floor).
            self._enter_hold()
            return
        lam_b, f_b = ls.best_measured()
        self._ls_best = (self._clip(self._z + lam_b * self._d), f_b) if lam_b > 0 else None
        z_new = self._clip(self._z + ls.lam_star * self._d)
        self._iteration += 1
        self._prev = (self._z.copy(), self._g.copy())
        self._z = z_new
        self._f = ls.f_star
        self._base_is_new = ls.f_star is None
        self._confirmed_here = False
        n_act = self._active().size
        if self._j < n_act:
            self._j += 1
        else:
            self._passes += 1
            self._k += 1
            self._j = 1
            moved = float(np.linalg.norm(self._z - self._x_k))
            self._x_k = self._z.copy()
            if moved < self._cfg.step_tol:
                self._enter_hold()
                return
        self._start_gradient(DFPState.GRADIENT)

    def _gains(self, W: float, z: np.ndarray | None = None) -> bool:
        """``W`` (measured at ``z``) beats the incumbent (the best point, at
        first the start pattern) by more than ``accept_sigmas`` noise
        standard deviations; ``cliff_accept_sigmas`` when ``z`` lies further
        up than the best on a cliff-side coordinate."""
        if not math.isfinite(self._best_f):
            return True
        sigmas = self._cfg.accept_sigmas
        if (self._cfg.cliff_accept_sigmas is not None and z is not None and
                any(z[i] > self._best_z[i] + 1e-9 for i in self._cliff)):
            sigmas = self._cfg.cliff_accept_sigmas
        return W < self._best_f - sigmas * self.noise_estimate()

    def _cliff_cap(self, i: int, reach: float) -> float:
        """Highest value of coordinate ``i`` a probe or trial of ``reach``
        units may take (see DFPConfig.cliff_reach_from_best)."""
        if self._cfg.cliff_reach_from_best and i in self._cliff:
            return min(self._hi[i], self._best_z[i] + reach)
        return self._hi[i]

    def _upgrade_to_central(self) -> bool:
        """Forward differences carry a bias h/2 W'' that can point the
        steepest-descent search the wrong way next to the minimum. Before
        declaring convergence, measure the opposite probes once (n more
        cycles) and retry with the central gradient. Returns False when
        there is nothing to upgrade."""
        if self._cfg.fd_scheme != "forward" or self._upgraded:
            return False
        h = self._cfg.fd_step
        extra: list[_Probe] = []
        coords = [pr.coord for pr in self._probes]
        for pr in self._probes:
            if coords.count(pr.coord) != 1:
                continue
            i = pr.coord
            room = (self._z[i] - self._lo[i]) if pr.offset > 0 else (self._hi[i] - self._z[i])
            step = min(h, room)
            if step >= 0.1 * h:
                extra.append(_Probe(i, -step if pr.offset > 0 else step))
        if not extra:
            return False
        self._upgraded = True
        self._probes += extra
        self._probes.sort(key=lambda pr: (pr.coord, -pr.offset))   # (+, -) per coordinate
        self._C = None
        self._prev = None
        self._j = 1
        self._state = DFPState.GRADIENT
        self._next_probe()
        return True

    def _confirm(self) -> bool:
        """Re-measure the base point and the gradient once and retry the
        line search with the averages (central differences). Returns False
        when already done for this point or disabled."""
        if (not self._cfg.confirm_failure or self._cfg.fd_scheme != "central"
                or self._confirmed_here):
            return False
        g_old, f_old = self._g.copy(), self._f_base
        self._f = None
        self._C = None
        self._j = 1
        self._start_gradient(DFPState.GRADIENT)
        self._confirm_old = (g_old, f_old)
        self._confirmed_here = True
        return True

    def _take_back(self) -> None:
        """A new point measured far worse than the best: return to the best
        point and restart the direction (C = I)."""
        self.n_takebacks += 1
        self._restart_at(self._best_z, f=None, fresh_step=self._cfg.initial_step,
                         takeback=True)

    # ---------------------------------------------------------------- hold

    def _enter_hold(self, keep_ref: bool = False) -> None:
        self._hold_last = None
        if self._recheck_ref is not None:
            cfg = self._cfg
            gained = self._best_f < self._recheck_ref * (1.0 - cfg.min_gain_rel)
            self._recheck_every = (cfg.recheck_interval if gained else
                                   min(int(self._recheck_every * cfg.recheck_backoff),
                                       cfg.recheck_interval_max))
            self._recheck_ref = None
        if not keep_ref:
            self._settle()
            self.n_converged += 1
            self._hold_ref = self._best_f
            self._hold_confirmed = False
        self._origin = self._best_z.copy()
        self._state = DFPState.CONVERGED
        self._hold_count = 0
        self._hold_window.clear()
        self._monitor.reset()
        self._z = self._best_z.copy()
        self._f = self._best_f if math.isfinite(self._best_f) else None
        self._req = _Request(self._best_z.copy(), _Kind.HOLD)

    def _settle(self) -> None:
        """A search that moved ends ``hold_offset`` from the best point it
        measured (see DFPConfig.hold_offset); the held level is learnt
        there again. One that did not move holds where it is, so repeated
        convergences do not walk the pattern away."""
        off = np.zeros(2)
        act = self._active()
        off[act] = np.asarray(self._cfg.hold_offset, float)[act]
        if not off.any() or same_array(self._best_z, self._origin):
            return
        self._best_z = self._clip(self._best_z + off)

    def _tell_hold(self, req: _Request, W: float) -> None:
        if self._hold_last is not None:
            self._noise_diffs.append(abs(W - self._hold_last))
        self._hold_last = W
        self._record_best(req.z, W)
        self._hold_window.append(W)
        self._hold_count += 1
        cfg = self._cfg
        if cfg.hold_detection == "cusum":
            # No periodic rechecks: probe again only when the held level rose,
            # or when the level learnt in the hold lies well above the energy
            # the convergence was judged on (a lucky or dropped-out reading).
            learning = self._monitor.learning
            drift = self._monitor.update(W)
            if learning and not self._monitor.learning:
                drift = self._monitor.level() > cfg.drift_factor * self._hold_ref
                # The learnt level (median of the hold's first readings) is
                # the held point's energy; the smoothed best may still carry
                # the reading the convergence was judged on.
                self._best_f = self._monitor.level()
                if not drift and not self._hold_confirmed and cfg.hold_confirm:
                    # One central-gradient check per convergence, against the
                    # level the hold just learnt: a convergence judged on a
                    # spiked or lucky reading is caught here, once.
                    self._hold_confirmed = True
                    self._recheck_ref = self._best_f
                    self._z = self._best_z.copy()
                    self._f = self._best_f
                    self._start_gradient(DFPState.RECHECK)
                    return
            if not drift:
                self._req = _Request(self._best_z.copy(), _Kind.HOLD)
                return
        else:
            drift = (len(self._hold_window) == self._hold_window.maxlen and
                     _median(self._hold_window) >
                     cfg.drift_factor * self._hold_ref +
                     max(cfg.spike_floor, cfg.noise_sigmas * self.noise_estimate()))
        if drift:
            # Confirmed by the median: the level moved, accept it as the
            # best point's energy before probing.
            self._best_f = _median(self._hold_window)
        if drift or self._hold_count >= self._recheck_every:
            if drift:
                self._recheck_every = cfg.recheck_interval
                self._recheck_ref = None
            else:
                self._recheck_ref = self._best_f
            self._z = self._best_z.copy()
            self._f = self._best_f
            self._hold_ref = self._best_f if drift else self._hold_ref
            self._start_gradient(DFPState.RECHECK)
            return
        self._req = _Request(self._best_z.copy(), _Kind.HOLD)
