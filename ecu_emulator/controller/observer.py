"""Observers of the controller: coil temperature (Eq. 14) and needle position.

Both work on a :class:`~ecu_emulator.controller.acquisition.SampledEvent`
only (sampled coil voltage and current, sampled supply voltage, and the
switching times the controller commanded); neither reads the plant's lift or
flux.

Position observer (sections 2.1 and 3.1, Eqs. 2 and 7):

0. Auto-zero (:class:`AutoZero`): the coil channels' offsets are measured
   on the idle coil before each switch-on and removed.
1. Flux from Eq. 2, ``N Phi(t) = integral of (u - R i) dt``, with ``R`` the
   coil resistance at the Eq. 14 temperature estimate
   (``CoilParameters.resistance_ohm``). Quadrature: a 4-point (cubic) rule
   inside each piece between commanded switching edges; an interval with an
   edge is split at the edge (the controller knows the edge times exactly
   because it generates them) and each side is extrapolated from its own
   piece. Across an edge while the needle rests at the pole (the switch-off
   edge) the saturated iron lets the current halve within microseconds;
   there the flux change comes from the magnetic model at x = stroke.
2. Drift correction with known states, what an FPGA can do after each
   event: the flux is 0 at switch-on; at the end of the record the needle
   rests on its seat, so the flux must equal the model's flux at x = 0 for
   the measured current; and when the current has settled before switch-off
   with the needle open, the flux must equal the model's flux at x =
   stroke (the steady state that Eq. 14 also uses). With both anchors two
   error terms are removed (``drift_model="two-term"``): a scale error of
   the flux (gain of the voltage channel) and a resistance error, which
   integrates as ``dR Q(t)`` with ``Q`` the charge (a wrong temperature
   estimate). With the end anchor only: the resistance term alone. A plain
   linear drift (``"time"``) is available for comparison; the brief's
   "remove linear drift" is exact for an offset, which the auto-zero
   already removed.
3. Lift from flux and current through the controller's own model of the
   magnetic circuit (:class:`MagneticModel`, nominal parameters): Eq. 7,
   ``N i = Phi (R_gap(g) + R_iron(Phi))`` with ``R_gap = g / (mu_0 A_gap)``
   (Eq. 6), is linear in the gap reluctance, so it is solved for the gap in
   closed form (no iteration needed), ``g = mu_0 A_gap (N i -
   Theta_iron(Phi)) / Phi`` with ``Theta_iron`` the iron MMF of Eqs. 3-5
   from the B-H curves (Eq. 1); ``x = g_residual + stroke - g``, clipped to
   ``[0, stroke]``.
4. Where the current (hence the flux) is nearly zero the gap is unobservable
   (0/0). The paper's sense stage keeps a current flowing while the valve
   closes; samples below ``i_min_A`` are filled from their observable
   neighbours (and 0 = on the seat before the current first rises).

Where the iron saturates (at the pole with more than ~1.5 A) the gap is
weakly observable: 15 nWb of flux is then 1 um of lift, which is why the
quadrature and the drift terms above matter.

The numerical steps are compiled (``_observer_kernel.py``, numba) with
numpy's rounding, so they give the numbers of the numpy code they replaced;
this module holds the models, the configuration and the typed results.

The bouncing energy of Eq. 16 is then
:func:`ecu_emulator.plant.energy.bouncing_energy` of the reconstructed lift,
the same function and window as Eq. 15 uses for the true lift.

Noise. Near the optimum the needle's whole deviation is a few um for some
0.3 ms of the 1.5 ms window; Eq. 16 squares the estimate, so the estimate's
noise adds its variance to W over the whole window. At the seat the sense
current is ~80 mA and the flux a few uWb, where 0.5 mA of white current
noise is ~1.6 um of lift per sample (``dx/di = -N / (R' phi)``) and the
flux integral's random walk from the voltage noise (tied down by the end
anchor) another ~0.5 um: the floor was 1-2x the true energy (Eq. 16 read
2.0-2.2x Eq. 15 at the optimum, median over the scatter). So
``reconstruct(..., noise_var=...)`` propagates the channels' white-noise
variances (measured by :class:`AutoZero` on the idle coil) to a variance
of the lift per sample, to first order: the current's directly through
Eq. 7, and the flux integral's as a random walk of step variance ``(var_u
+ R^2 var_i) (dt / N)^2`` minus the drift correction (linear in the
anchors' errors, each anchor also carrying the model-flux error of its
mean current); and the seat energy is
:func:`~ecu_emulator.plant.energy.debiased_energy` of the unclipped lift
(the clip at the seat would rectify the noise instead). At the pole the
current noise is ~0.1 um (the flux is ~70 uWb) and the clip removes a
systematic overshoot of the saturated iron's estimate (~0.5 um beyond the
stop), so the opening energy stays the clipped Eq. 16.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import EllipsisType
from typing import cast

import numpy as np
from scipy.linalg import lapack

from ..plant._numpy_exact import np_mean
from ..plant.energy import EnergyWindow, bouncing_energy, debiased_energy
from ..plant.materials import MU_0
from ..plant.parameters import CoilParameters, InjectorParameters, default_injector
from ..plant.temperature import coil_temperature_C
from . import _observer_kernel as _k
from .acquisition import SampledEvent

__all__ = ["MagneticModel", "ObserverConfig", "PositionObserver", "Reconstruction",
           "SteadyState", "TemperatureObserver", "TemperatureObserverConfig", "find_steady_state",
           "lift_error_stats", "AutoZero",
           "MotionOnset", "ONSET_THRESHOLD", "motion_onset"]


# --------------------------------------------------------------------------
# The controller's model of the magnetic circuit (Eqs. 1, 3-7)
# --------------------------------------------------------------------------

class MagneticModel:
    """Static magnetic circuit of the nominal injector, vectorised (Eqs. 1, 3-7).

    Built from nominal parameters (the controller does not know a cylinder's
    scatter). Flux ``phi`` [Wb] is the core flux per turn, as in the plant.
    The iron MMF ``Theta_iron(phi)`` (Eqs. 1, 3-5) is tabulated once on a
    dense uniform flux grid (as the FPGA would hold it in a ROM): one linear
    interpolation per sample instead of three B-H look-ups.
    """

    #: Points of the iron-MMF table (uniform in flux, 0 .. phi_max).
    TABLE_POINTS = 8192

    def __init__(self, params: InjectorParameters | None = None) -> None:
        params = params or default_injector()
        m = params.magnetic
        self.n_turns = params.coil.n_turns
        self.stroke_m = params.mechanics.stroke_m
        self.g_residual_m = m.g_residual_m
        self.a_gap_m2 = m.a_gap_m2
        self._r_gap_per_m = 1.0 / (MU_0 * m.a_gap_m2)
        iron = ((m.core, m.l_core_m, m.a_core_m2),          # Eq. 3
                (m.casing, m.l_casing_m, m.a_casing_m2),    # Eq. 4
                (m.plunger, m.l_plunger_m, m.a_plunger_m2))  # Eq. 5
        # Up to 2.5 T in the narrowest section: far beyond any working flux.
        self._phi_max = 2.5 * min(a for _, _, a in iron)
        self._phi_grid = np.linspace(0.0, self._phi_max, self.TABLE_POINTS)
        self._theta_grid = cast(np.ndarray, sum(length * curve.h_of_b(self._phi_grid / area)
                                                for curve, length, area in iron))
        # np.interp's interval slopes (the same quotients it computes) and
        # the points per Wb, for the kernels' look-up.
        self._theta_slopes = np.append(np.diff(self._theta_grid) / np.diff(self._phi_grid), 0.0)
        self._grid_inv = (self.TABLE_POINTS - 1) / self._phi_max
        # Beyond the table every material is saturated: dB/dH = mu_0.
        self._slope_end = sum(length / (MU_0 * area) for _, length, area in iron)

    def gap_m(self, lift_m: np.ndarray | float) -> np.ndarray:
        """Air gap [m] at lift [m] (DESIGN.md: g = g_residual + stroke - x)."""
        return self.g_residual_m + self.stroke_m - np.asarray(lift_m, float)

    def _kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                    float, float, float, float, float, float]:
        """The model as the kernels take it (after ``n_turns``); a fixed-length
        tuple so that mypy can check the kernels' argument counts."""
        return (self._phi_grid, self._theta_grid, self._theta_slopes, self._grid_inv,
                self._phi_max, self._slope_end, self._r_gap_per_m, self.g_residual_m,
                self.stroke_m)

    def iron_mmf_A(self, phi_Wb: np.ndarray | float) -> np.ndarray:
        """MMF [A] across core, casing and plunger at flux ``phi`` (Eqs. 1, 3-5); odd.
        Linear interpolation in the table, linear beyond it (saturated)."""
        phi = np.asarray(phi_Wb, float)
        out = _k.iron_mmf_array(np.ascontiguousarray(phi).ravel(), *self._kernel_args()[:6])
        return out.reshape(phi.shape)

    def current_A(self, phi_Wb: np.ndarray | float, lift_m: np.ndarray | float) -> np.ndarray:
        """Coil current [A] at flux [Wb] and lift [m] (Eq. 7)."""
        phi = np.asarray(phi_Wb, float)
        theta = phi * self.gap_m(lift_m) * self._r_gap_per_m + self.iron_mmf_A(phi)
        return theta / self.n_turns

    def flux_Wb(self, i_A: np.ndarray | float, lift_m: np.ndarray | float,
                iterations: int = 50) -> np.ndarray:
        """Flux [Wb] at current [A] and lift [m]: Eq. 7 solved for the flux.

        The MMF is strictly increasing in the flux. For one lift (scalar) the
        MMF table at that gap is inverted by interpolation; for an array of
        lifts, a vectorised bisection on ``[0, N i / R_gap]`` (the iron only
        adds MMF). Odd in i.
        """
        i = np.asarray(i_A, float)
        if np.ndim(lift_m) == 0:
            out = _k.flux_array_at_lift(np.ascontiguousarray(i).ravel(), float(lift_m),
                                        self.n_turns, *self._kernel_args())
            return out.reshape(i.shape)
        x = np.broadcast_to(np.asarray(lift_m, float), i.shape)
        sign = np.sign(i)
        mag = np.abs(i)
        lo = np.zeros_like(mag)
        hi = self.n_turns * mag / (self.gap_m(x) * self._r_gap_per_m)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            too_much = self.current_A(mid, x) > mag
            hi = np.where(too_much, mid, hi)
            lo = np.where(too_much, lo, mid)
        return sign * 0.5 * (lo + hi)

    def lift_m(self, phi_Wb: np.ndarray, i_A: np.ndarray) -> np.ndarray:
        """Lift [m] from flux [Wb] and current [A]: Eq. 7 solved for the gap.

        Not clipped and undefined where ``phi`` is 0 (callers mask those).
        """
        phi, i = np.broadcast_arrays(np.asarray(phi_Wb, float), np.asarray(i_A, float))
        out = _k.lift_array(np.ascontiguousarray(phi).ravel(), np.ascontiguousarray(i).ravel(),
                            self.n_turns, *self._kernel_args())
        return out.reshape(phi.shape)


# --------------------------------------------------------------------------
# Steady state before switch-off (shared by Eq. 14 and the drift correction)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class SteadyState:
    """The settled current before switch-off: window [s], mean current [A],
    mean supply voltage [V] (supply channel), mean coil voltage [V] (coil
    channel: the coil is switched to the battery then), and the current's
    change over the window [A]."""

    t_start_s: float
    t_end_s: float
    i_A: float
    u_supply_V: float
    u_coil_V: float
    di_A: float


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


class AutoZero:
    """Offsets of one cylinder's coil-voltage and coil-current channels from
    the pre-trigger samples of the idle coil (true value 0), averaged over
    events: the offsets drift with temperature over minutes, while one
    event's 50 samples leave a few mV of noise on the voltage offset, which
    the flux integral turns into a drift of ~0.1 uWb per record.

    ``n_max`` [events]: running mean up to this many events, then an
    exponential average with the same weight (tracks slow drift).
    """

    def __init__(self, n_max: int = 32) -> None:
        if n_max < 1:
            raise ValueError("n_max must be >= 1")
        self.n_max = n_max
        self.n = 0
        self.offset_u_V = 0.0
        self.offset_i_A = 0.0
        #: White-noise variances [V^2], [A^2] of the two channels (the
        #: pre-trigger samples' variance about their own mean, averaged the
        #: same way); the position observer's noise model uses them.
        self.var_u_V2 = 0.0
        self.var_i_A2 = 0.0

    @property
    def noise_var(self) -> tuple[float, float] | None:
        """``(var_u [V^2], var_i [A^2])`` once an event was seen, else None."""
        return (self.var_u_V2, self.var_i_A2) if self.n else None

    def apply(self, event: SampledEvent) -> SampledEvent:
        """Update the offsets with this event's pre-trigger samples and
        return the event with them removed (pre-trigger samples dropped)."""
        if event.i_coil_zero_A.size:
            self.n = min(self.n + 1, self.n_max)
            w = 1.0 / self.n
            u0, i0 = event.u_coil_zero_V, event.i_coil_zero_A
            mu, mi = float(np_mean(u0, 0, u0.size)), float(np_mean(i0, 0, i0.size))
            self.offset_u_V += w * (mu - self.offset_u_V)
            self.offset_i_A += w * (mi - self.offset_i_A)
            if u0.size > 1:
                self.var_u_V2 += w * (float(np.var(u0, ddof=1)) - self.var_u_V2)
                self.var_i_A2 += w * (float(np.var(i0, ddof=1)) - self.var_i_A2)
        if self.n == 0:
            return event
        return SampledEvent(event.t_s, event.u_coil_V - self.offset_u_V,
                            event.i_coil_A - self.offset_i_A, event.u_supply_V, event.t_inj_s,
                            event.edges_s, _EMPTY, _EMPTY)


def find_steady_state(event: SampledEvent, t_window_s: float, t_guard_s: float,
                      max_rel_change: float) -> SteadyState | None:
    """The window ``[t_inj - t_guard - t_window, t_inj - t_guard]`` if the
    current is settled there: no commanded edge inside, and the change of the
    current across the window (difference of the means of its two halves,
    which averages the noise) below ``max_rel_change`` of its mean."""
    found, t0, t1, i_mean, u_s, u_c, di = _k.steady_state_kernel(
        event.t_s, event.i_coil_A, event.u_supply_V, event.u_coil_V, _edge_array(event),
        event.t_inj_s, t_window_s, t_guard_s, max_rel_change)
    return SteadyState(t0, t1, i_mean, u_s, u_c, di) if found else None


def _edge_array(event: SampledEvent) -> np.ndarray:
    return np.array(event.edges_s, dtype=float)


# --------------------------------------------------------------------------
# Coil temperature observer (Eq. 14)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class TemperatureObserverConfig:
    """Tuning of the Eq. 14 observer (engineering assumptions).

    - ``t_window_s``: 0.5 ms of settled current before switch-off (at 12 V
      the current settles ~2.4 ms after switch-on; a 4.5 ms pulse leaves 2 ms).
    - ``t_guard_s``: 50 us kept clear of the switch-off edge.
    - ``max_rel_change``: settled if the current changes < 0.5 % across the
      window (the L/R tail is then < 0.2 K of temperature).
    - ``smoothing``: first-order filter weight per event: the coil's thermal
      time constant is tens of seconds (hundreds of cycles), so averaging
      over a few events costs no tracking and halves the noise.
    - ``voltage_channel``: where ``u_batt,ss`` is read. ``"coil"``: the coil
      voltage channel while the coil is switched to the battery (the
      voltage at the coil, the same channel the flux integral uses, so the
      two channels' gain errors cannot make ``u - R i`` drift at the steady
      state); ``"supply"``: the battery channel, literally Eq. 14.
    """

    t_window_s: float = 0.5e-3
    t_guard_s: float = 50e-6
    max_rel_change: float = 5e-3
    smoothing: float = 0.5
    voltage_channel: str = "coil"

    def __post_init__(self) -> None:
        if not 0.0 < self.smoothing <= 1.0:
            raise ValueError("smoothing must be in (0, 1]")
        if self.voltage_channel not in ("coil", "supply"):
            raise ValueError("voltage_channel must be 'coil' or 'supply'")


class TemperatureObserver:
    """Coil temperature from the steady supply voltage and current (Eq. 14).

    ``theta = k_cu u_batt,ss / i_c,ss`` with the nominal coil's ``k_cu``
    (``ecu_emulator.plant.temperature``). With a coil whose resistance is off
    nominal the estimate is off by the same "equivalent temperature", but
    ``resistance_ohm`` (the nominal law at the estimate) is then exactly the
    measured ``u/i``, which is what the flux observer and the table need.
    ``bias_C`` adds a deliberate error (for the observer-error benchmark).
    """

    def __init__(self, coil: CoilParameters | None = None,
                 config: TemperatureObserverConfig | None = None,
                 initial_C: float = 20.0, bias_C: float = 0.0) -> None:
        self.coil = coil or CoilParameters()
        self.config = config or TemperatureObserverConfig()
        self._estimate = float(initial_C)
        self.bias_C = float(bias_C)
        self.n_updates = 0
        self.last_steady: SteadyState | None = None

    @property
    def estimate_C(self) -> float:
        """Current estimate [deg C] (including ``bias_C``)."""
        return self._estimate + self.bias_C

    @property
    def resistance_ohm(self) -> float:
        """Coil resistance [ohm] at the estimate (nominal copper law)."""
        return self.coil.resistance_ohm(self.estimate_C)

    def reset(self, initial_C: float) -> None:
        """Forget the history and start from ``initial_C`` [deg C]."""
        self._estimate = float(initial_C)
        self.n_updates = 0

    def seed(self, theta_C: float) -> None:
        """Start from a measured value [deg C] (the key-on coil diagnostic,
        without ``bias_C``): the next event's value is averaged with it."""
        self._estimate = float(theta_C)
        self.n_updates = 1

    def update(self, event: SampledEvent) -> float | None:
        """Update from one event; returns this event's raw Eq. 14 value
        [deg C] or None when the current had not settled (estimate kept)."""
        c = self.config
        ss = find_steady_state(event, c.t_window_s, c.t_guard_s, c.max_rel_change)
        self.last_steady = ss
        if ss is None:
            return None
        u_ss = ss.u_coil_V if c.voltage_channel == "coil" else ss.u_supply_V
        theta = coil_temperature_C(u_ss, ss.i_A, self.coil)               # Eq. 14
        a = 1.0 if self.n_updates == 0 else c.smoothing
        self._estimate += a * (theta - self._estimate)
        self.n_updates += 1
        return theta


# --------------------------------------------------------------------------
# Position observer
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class ObserverConfig:
    """Tuning of the position observer (engineering assumptions).

    - ``i_min_A``: below 30 mA (2.5 % of the pull-in current) the gap is not
      observable: the flux is then a few uWb and 0.1 uWb of error is tens of
      um of lift. The sense stage's ~80 mA stays above it.
    - ``t_end_avg_s``: the end state is averaged over the last 0.3 ms of the
      record (30 samples: noise / 5.5), where the needle rests on its seat.
    - ``drift_model``: ``"two-term"`` (default: flux scale and resistance
      error through both anchors, see the module docstring); ``"charge"``
      or ``"time"``: each anchor's error spread back to the previous anchor
      in proportion to the charge (exact for a resistance error) or to the
      time (exact for an offset). Without the open anchor, two-term falls
      back to ``"charge"``.
    - ``use_open_state``: also anchor at the open steady state before
      switch-off (flux = model flux at x = stroke). Without it the
      correction is one piece from switch-on to the end of the record.
    - ``smoothing``: filter current and flux (5-tap binomial) before Eq. 7.
      Off by default: it halves the lift noise on the seat but rounds the
      sharp lift peak of an impact, and the energy window opens at the first
      arrival within 2 % of the stroke, so a peak estimated 2 % low moves
      the window (and W) a lot.
    - ``rest_tolerance``: the needle counts as resting at the pole across a
      commanded edge when the preliminary estimate stays within this
      fraction of the stroke of it for the 4 samples before the edge (at
      the steady state it is exactly at the stroke, clipped). The
      preliminary estimate for this test is corrected by the flux error at
      the open steady state when the needle is open there (after it: plus
      the raw flux's drift rate over the steady window, where the true flux
      is constant, which a resistance error makes ~4 nWb/us; before it:
      scaled by the charge), else by the end state's: the end
      state's error includes the switch-off edge itself while it is not yet
      bridged (some 70 nWb), which put the needle 1-2 um short of the pole
      on some boards (0.1 % voltage-gain errors), left the edge unbridged
      and the opening energy 3-5x too high.
    - ``t_window_s``, ``t_guard_s``, ``max_rel_change``: the open steady
      state (as for Eq. 14); ``open_fraction``: the preliminary estimate
      must put the needle beyond this fraction of the stroke there.
    """

    i_min_A: float = 0.03
    t_end_avg_s: float = 0.3e-3
    drift_model: str = "two-term"
    use_open_state: bool = True
    smoothing: bool = False
    rest_tolerance: float = 0.005
    t_window_s: float = 0.5e-3
    t_guard_s: float = 50e-6
    max_rel_change: float = 5e-3
    open_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.drift_model not in ("charge", "time", "two-term"):
            raise ValueError(f"drift_model {self.drift_model!r} is not 'charge', 'time' "
                             "or 'two-term'")
        if not self.i_min_A > 0:
            raise ValueError("i_min_A must be > 0")


@dataclass(frozen=True)
class Reconstruction:
    """Result of one event: reconstructed flux [Wb] and lift [m] per sample,
    the observable mask, and the drift correction applied: the anchor times
    [s] (after switch-on) and the flux errors found there [Wb]."""

    t_s: np.ndarray
    flux_Wb: np.ndarray
    lift_m: np.ndarray
    observable: np.ndarray
    stroke_m: float
    t_off_s: float
    r_used_ohm: float
    anchors_s: tuple[float, ...]
    anchor_errors_Wb: tuple[float, ...]
    drift_model: str
    steady: SteadyState | None = field(default=None)
    #: The lift before the clip to [0, stroke] [m] (None: not kept).
    lift_raw_m: np.ndarray | None = field(default=None)
    #: Variance of the lift from the channels' white noise [m^2] per sample
    #: from the switch-off edge on, where the seat energy uses it (0 before;
    #: None: no noise model given to ``reconstruct``).
    lift_var_m2: np.ndarray | None = field(default=None)

    def bouncing_energy(self, stop: str, window: EnergyWindow | None = None) -> float:
        """Eq. 16 from the reconstructed lift, same function and window as Eq. 15.

        At the seat, with a noise model (``lift_var_m2``), the expected
        contribution of the noise is removed (:func:`debiased_energy`,
        see "Noise" in the module docstring)."""
        w = window or EnergyWindow()
        if stop == "seat" and self.lift_var_m2 is not None and self.lift_raw_m is not None:
            return debiased_energy(self.t_s, self.lift_m, self.lift_raw_m, self.lift_var_m2,
                                   self.stroke_m, self.t_off_s, stop, w)
        return bouncing_energy(self.t_s, self.lift_m, self.stroke_m, self.t_off_s, stop, w)


_DRIFT_CODES = {"charge": _k.DRIFT_CHARGE, "time": _k.DRIFT_TIME, "two-term": _k.DRIFT_TWO_TERM}


def _solve_2x2(a: np.ndarray, e0: float, e1: float) -> tuple[float, float]:
    """``np.linalg.solve(a.reshape(2, 2), [e0, e1])`` through LAPACK's dgesv
    directly (the same routine and numbers; numpy's wrapper cost 9 us a
    call, a tenth of the whole reconstruction, scipy's 0.7 us). Raises
    ``numpy.linalg.LinAlgError`` when the system is singular, as ``solve``
    does."""
    _, _, x, info = lapack.dgesv(a.reshape(2, 2), np.array([e0, e1]))
    if info != 0:
        raise np.linalg.LinAlgError("two-term drift system is singular")
    return float(x[0]), float(x[1])


class PositionObserver:
    """Needle position from coil voltage and current (see the module docstring).

    The numerical steps (quadrature with the edges, drift anchors,
    Eq. 7 per sample, filling the unobservable samples) are compiled in
    ``_observer_kernel.reconstruct_kernel``; this class holds the model and
    the configuration and types the result.
    """

    def __init__(self, params: InjectorParameters | None = None,
                 config: ObserverConfig | None = None) -> None:
        self.params = params or default_injector()
        self.config = config or ObserverConfig()
        self.model = MagneticModel(self.params)
        self._drift_code = _DRIFT_CODES[self.config.drift_model]

    def reconstruct(self, event: SampledEvent, r_coil_ohm: float,
                    steady: SteadyState | None | EllipsisType = ...,
                    noise_var: tuple[float, float] | None = None) -> Reconstruction:
        """Reconstruct flux and lift of one event with coil resistance ``r_coil_ohm`` [ohm].

        ``steady``: the event's open steady state if the caller already has
        it for this observer's window (:func:`find_steady_state` with
        ``t_window_s``, ``t_guard_s``, ``max_rel_change``); by default it is
        found here. ``noise_var``: the white-noise variances ``(var_u
        [V^2], var_i [A^2])`` of the coil channels (:attr:`AutoZero.noise_var`);
        with them the result carries the lift's error variance (module
        docstring, "Noise"). Raises ``numpy.linalg.LinAlgError`` when the
        two-term drift system is singular."""
        c = self.config
        model = self.model
        if steady is ...:
            steady = find_steady_state(event, c.t_window_s, c.t_guard_s, c.max_rel_change)
        edges = np.array([e for e in event.edges_s if e > 0.0], dtype=float)
        has_ss = steady is not None
        ss = (steady.t_start_s, steady.t_end_s, steady.i_A) if steady is not None else (0.0, 0.0, 0.0)
        args = (model.n_turns, *model._kernel_args())
        phi_raw, q, i_f, cuts, n_a, anchors_t, anchors_w, anchors_e, two_term, system = \
            _k.reconstruct_anchors(
                event.t_s, event.u_coil_V, event.i_coil_A, edges, float(r_coil_ohm), *args,
                c.i_min_A, c.t_end_avg_s, self._drift_code, c.use_open_state, c.smoothing,
                c.rest_tolerance, c.open_fraction, has_ss, *ss)
        c0 = c1 = 0.0
        if two_term:
            # Two error terms through the two anchors: a scale error of the
            # flux (gain of the voltage channel) and a charge-proportional
            # one (resistance error). Offsets are gone with the auto-zero.
            c0, c1 = _solve_2x2(system, float(anchors_e[1]), float(anchors_e[2]))
        phi, x, x_raw, observable = _k.reconstruct_lift(
            event.t_s, phi_raw, q, i_f, cuts, *args, c.i_min_A, self._drift_code, c.smoothing,
            n_a, anchors_t, anchors_w, anchors_e, two_term, float(c0), float(c1))
        var = None
        if noise_var is not None:
            var = self._lift_variance(event, r_coil_ohm, steady, noise_var, phi, phi_raw, q, i_f,
                                      observable, n_a, anchors_t, anchors_w, two_term, system)
        n_a -= 1
        mode = "two-term" if two_term else f"{c.drift_model}-{n_a}"
        return Reconstruction(t_s=event.t_s, flux_Wb=phi, lift_m=x, observable=observable,
                              stroke_m=model.stroke_m, t_off_s=event.t_off_s,
                              r_used_ohm=float(r_coil_ohm),
                              anchors_s=tuple(float(v) for v in anchors_t[1:n_a + 1]),
                              anchor_errors_Wb=tuple(float(v) for v in anchors_e[1:n_a + 1]),
                              drift_model=mode, steady=steady, lift_raw_m=x_raw,
                              lift_var_m2=var)

    def _lift_variance(self, event: SampledEvent, r_coil_ohm: float, steady: SteadyState | None,
                       noise_var: tuple[float, float], phi: np.ndarray, phi_raw: np.ndarray,
                       q: np.ndarray, i_f: np.ndarray, observable: np.ndarray, n_a: int,
                       anchors_t: np.ndarray, anchors_w: np.ndarray, two_term: bool,
                       system: np.ndarray) -> np.ndarray:
        """The lift's error variance per sample [m^2] (module docstring, "Noise")."""
        t = event.t_s
        n = t.size
        k_end = int(np.searchsorted(t, t[n - 1] - self.config.t_end_avg_s, side="left"))
        a_ss = b_ss = 0
        if steady is not None and n_a == 3:          # the open state is an anchor
            a_ss = int(np.searchsorted(t, steady.t_start_s, side="left"))
            b_ss = int(np.searchsorted(t, steady.t_end_s, side="right"))
        w_ss, w_end = _k.correction_weights(t, phi_raw, q, self._drift_code, n_a, anchors_t,
                                            anchors_w, two_term, *(float(v) for v in system))
        return _k.lift_variance(t, phi, phi_raw, q, i_f, observable, self.model.n_turns,
                                *self.model._kernel_args(), float(r_coil_ohm),
                                float(noise_var[0]), float(noise_var[1]), a_ss, b_ss, k_end,
                                w_ss, w_end, max(int(np.searchsorted(t, event.t_off_s)) - 1, 0))


@dataclass(frozen=True)
class MotionOnset:
    """When the needle starts to move [s]: ``lift_off_s`` from switch-on (it
    leaves the seat), ``release_s`` from switch-off (it leaves the pole);
    None when not seen. Threshold: ``ONSET_THRESHOLD`` of the stroke."""

    lift_off_s: float | None
    release_s: float | None


#: Fraction of the stroke that counts as "moved" for the motion onset: 10 um
#: of 300 um, well above the observer's noise on the seat (~1 um) and where
#: the iron is not yet saturated (the estimate is good there).
ONSET_THRESHOLD = 1.0 / 30.0


def motion_onset(t_s: np.ndarray, lift_m: np.ndarray, stroke_m: float,
                 t_off_s: float) -> MotionOnset:
    """Motion onsets of one event from a (true or reconstructed) lift.

    Lift-off: the needle's last upward crossing of ``ONSET_THRESHOLD``
    stroke before it first passes half the stroke (after switch-on); release:
    its last downward crossing of ``(1 - ONSET_THRESHOLD)`` stroke before it
    first falls below half the stroke (after switch-off, and only if it was
    open at switch-off). Walking back from the half-stroke passage ignores a
    noisy sample near the seat at low current, where the estimate is poor;
    the crossing time is linear between samples. None when the needle never
    gets there. The base-value table stores brake positions after these
    onsets (scripts/calibrate_lut.py)."""
    has_lo, lift_off, has_rel, release = _k.motion_onset_kernel(
        np.ascontiguousarray(t_s, dtype=float), np.ascontiguousarray(lift_m, dtype=float),
        float(stroke_m), float(t_off_s), ONSET_THRESHOLD)
    return MotionOnset(float(lift_off) if has_lo else None,
                       float(release) if has_rel else None)


def lift_error_stats(true_t_s: np.ndarray, true_lift_m: np.ndarray, rec: Reconstruction,
                     impact_times_s: tuple[float, ...] = ()) -> dict:
    """Lift error of a reconstruction against a true lift [m]: RMS over the
    record, max, and the error at each impact time (interpolated)."""
    err = rec.lift_m - np.interp(rec.t_s, true_t_s, true_lift_m)
    at = [float(np.interp(ti, rec.t_s, rec.lift_m) - np.interp(ti, true_t_s, true_lift_m))
          for ti in impact_times_s]
    return {"rms_m": float(math.sqrt(np.mean(err ** 2))), "max_abs_m": float(np.max(np.abs(err))),
            "at_impacts_m": at}
