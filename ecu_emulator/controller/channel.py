"""One cylinder's controller: observers, two DFP optimisers, table, modes.

The paper's FPGA runs, per injector, one optimiser for the opening brake and
one for the closing brake (section 6: eight for four cylinders). A
:class:`CylinderController` is one injector's share of it:

* per engine cycle :meth:`CylinderController.next_pattern` gives the pulse
  pattern to fire (from the optimisers, the table, a manual override or no
  brake at all, by mode), always inside the :class:`SafeLimits`;
* :meth:`CylinderController.measure` takes the sampled event and runs the
  observers (auto-zero, Eq. 14 temperature, flux -> position), computes the
  two Eq. 16 energies and tells each optimiser its own;
* :meth:`CylinderController.reinit` is the pre-initialisation step of
  section 5.2: the optimisers restart from the look-up table's base values
  at the measured operating point. As in Eqs. 17-18, the optimisers tune
  the offsets ``dt_p``, ``dt_b`` from the base values, which follow the
  measured operating point every cycle (a warm-up moves the base, the
  optimiser's offsets stay valid);
* converged patterns are written back into the table (learning, beyond the
  paper), so a return to an operating point starts closer.

Base values relative to the motion onset (beyond the paper). The optimal
brake position follows the needle's motion, whose start moves strongly and
nonlinearly with supply voltage, coil temperature and gas pressure (lift-off
at 1.6 ms at 10 V, 1.0 ms at 13.5 V). Stored as absolute times, a coarse
table interpolates the position 50-100 us off, i.e. past the cliff of the
energy landscape (a brake a few us too late lets the needle hit at full
speed). The table (:class:`BaseTable`) therefore stores the brake position
after the motion onset (lift-off from the seat for the opening brake,
departure from the pole for the closing one,
:func:`~ecu_emulator.controller.observer.motion_onset`), plus the nominal
onsets over the operating point. The controller expects a cylinder's onset
at the nominal onset (at the measured operating point, with the Eq. 14
temperature, which also absorbs a coil's resistance scatter) plus this
cylinder's own offset, learnt from the onsets its position observer sees in
"clean" events (no brake pulse of that stop before the onset, so the brake
did not move it). Before any event is seen, the key-on coil diagnostic
(:meth:`CylinderController.key_on`) gives the coil's resistance, so the very
first event is braked from the onsets predicted at its equivalent
temperature, early by a margin (the energy landscape's cliff is on the late
side). At an operating point the cylinder has not visited, its offset from
the calibrated onsets is carried over as an equivalent rail pressure (the
preload scatter acts as one, :meth:`BaseTable.onset_per_bar_s`); where it has
seen clean onsets, its learnt onset table is trusted. The optimisers
themselves work in absolute times (Eqs. 17-18).

Robustness (the energy landscape has a cliff next to its minimum: a brake a
few us too late or too long lets the needle hit at full speed or fall
back, W x10-x1000): the DFP's own bounded steps (max 15 us / 45 us per line
minimisation, 2.5 us toward a later brake, probes of 2.5 us there, see
:func:`_dfp_tuned`) and take-back of a much worse point; a trust box of
+-(40 us, 120 us) around the table's base values; a fence that moves the
trust box's bound halfway back toward the best point whenever a probe or
trial lands on the cliff (it is not tried again until the next
reinitialisation); and a guard that restarts from the base values at once
when the held best pattern itself falls over the cliff (the landscape
moved under it, e.g. during a warm-up).

All state lives in the objects; nothing is module-level mutable.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..ecu_types import (ControlMode, OptimiserState, PulsePatternUs, ReinitReason,
                         UnsafePatternError)
from ..plant.energy import EnergyWindow
from ..plant._numpy_exact import np_mean
from ..plant.parameters import InjectorParameters, default_injector
from ..plant.temperature import coil_temperature_C
from .acquisition import SampledEvent
from .dfp import DFPConfig, DFPState, PatternBounds, SearchMode, Vector, same_array
from .strategies import Strategy, check_strategy, make_strategy
from .lookup_table import LookupTable, Stop
from .monitor import MonitorConfig
from .observer import (AutoZero, MotionOnset, ObserverConfig, PositionObserver, Reconstruction,
                       TemperatureObserver, TemperatureObserverConfig, find_steady_state,
                       motion_onset)

log = logging.getLogger(__name__)

__all__ = ["BaseTable", "ChannelConfig", "ChannelMeasurement", "CylinderController",
           "SafeLimits", "STOPS", "default_table_path"]

US = 1e-6
#: Settled window of the key-on coil diagnostic [s] (:meth:`CylinderController.key_on`):
#: 6 ms of the sense stage's current, 600 samples (the voltage's noise / 25).
KEY_ON_WINDOW_S = 6e-3

#: The two stops of one injector: (name used by the Ecu API, table stop, energy stop).
STOPS = (("opening", Stop.OPENING, "pole"), ("closing", Stop.CLOSING, "seat"))
#: A stop's index in the (opening, closing) pairs of the configuration.
STOP_INDEX = {name: k for k, (name, _, _) in enumerate(STOPS)}


def default_table_path() -> Path:
    """The shipped base-value table (written by scripts/calibrate_lut.py)."""
    return Path(__file__).resolve().parents[1] / "data" / "base_lut.json"


# --------------------------------------------------------------------------
# Safe limits
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class SafeLimits:
    """The box of allowed brake pulses [s], per coordinate.

    Derived from the injection window by :meth:`from_window` so that the box
    alone guarantees: the opening brake lies inside the main pulse and keeps
    ``edge_margin_s`` from both its edges; the closing brake starts
    ``edge_margin_s`` after switch-off and ends ``end_margin_s`` before the
    end of the record (the needle must rest on its seat there: the
    observer's end anchor); no width is negative. Coordinates: ``t_p_o``
    from switch-on, ``t_p_c`` from switch-off.
    """

    t_p_o: tuple[float, float]
    t_b_o: tuple[float, float]
    t_p_c: tuple[float, float]
    t_b_c: tuple[float, float]
    # Built by __post_init__; not compared, hashed or shown: equality stays the four ranges'.
    _boxes: dict[str, PatternBounds] = field(init=False, repr=False, compare=False)
    _box_arrays: dict[str, tuple[np.ndarray, np.ndarray]] = field(init=False, repr=False, compare=False)

    @classmethod
    def from_window(cls, t_inj_s: float, t_record_after_off_s: float,
                    edge_margin_s: float = 100e-6, end_margin_s: float = 1.0e-3,
                    t_b_max_open_s: float = 0.8e-3, t_b_max_close_s: float = 1.0e-3
                    ) -> "SafeLimits":
        """Limits for a main pulse of ``t_inj_s`` and a record of
        ``t_record_after_off_s`` after switch-off (assumptions: 100 us from
        any edge, so a brake never merges with or cancels an edge; 1 ms of
        rest before the record ends; widths up to 0.8 / 1.0 ms, twice the
        largest calibrated brake). Raises ValueError if no box fits."""
        tb_o = min(t_b_max_open_s, t_inj_s - 2 * edge_margin_s - 100e-6)
        hi_po = t_inj_s - edge_margin_s - tb_o
        span_c = t_record_after_off_s - end_margin_s
        tb_c = min(t_b_max_close_s, span_c - edge_margin_s - 100e-6)
        hi_pc = span_c - tb_c
        if tb_o <= 0 or hi_po < edge_margin_s or tb_c <= 0 or hi_pc < edge_margin_s:
            raise ValueError(f"no safe brake window for t_inj = {t_inj_s * 1e6:.0f} us and a "
                             f"record of {t_record_after_off_s * 1e6:.0f} us after switch-off")
        return cls((edge_margin_s, hi_po), (0.0, tb_o), (edge_margin_s, hi_pc), (0.0, tb_c))

    def __post_init__(self) -> None:
        # The boxes are asked for several times per cycle: built once (the
        # limits are frozen).
        boxes = {"opening": PatternBounds((self.t_p_o[0], self.t_b_o[0]),
                                          (self.t_p_o[1], self.t_b_o[1])),
                 "closing": PatternBounds((self.t_p_c[0], self.t_b_c[0]),
                                          (self.t_p_c[1], self.t_b_c[1]))}
        object.__setattr__(self, "_boxes", boxes)
        object.__setattr__(self, "_box_arrays", {k: (np.asarray(b.lo, float),
                                                     np.asarray(b.hi, float))
                                                 for k, b in boxes.items()})

    def bounds(self, stop: str) -> PatternBounds:
        """The optimiser's box [t_p, t_b] [s] of one stop ("opening"/"closing")."""
        return self._boxes["opening" if stop == "opening" else "closing"]

    def clip(self, stop: str, y: Vector) -> np.ndarray:
        """``y = [t_p, t_b]`` [s] clipped into the box of ``stop``."""
        lo, hi = self._box_arrays["opening" if stop == "opening" else "closing"]
        return np.minimum(np.maximum(np.asarray(y, float), lo), hi)

    def as_us_dict(self) -> dict:
        """``{"t_p_o_us": (lo, hi), ...}`` in microseconds (CAN node, bench)."""
        return {f"{name}_us": (getattr(self, name)[0] / US, getattr(self, name)[1] / US)
                for name in ("t_p_o", "t_b_o", "t_p_c", "t_b_c")}

    def check(self, pattern: PulsePatternUs) -> None:
        """Raise :class:`UnsafePatternError` naming the first coordinate
        outside the box (tolerance 1e-6 us for rounding)."""
        for name, (lo, hi) in self.as_us_dict().items():
            v = getattr(pattern, name)
            if not math.isfinite(v):
                raise UnsafePatternError(f"{name} = {v!r} is not a finite number")
            if v < lo - 1e-6 or v > hi + 1e-6:
                raise UnsafePatternError(f"{name} = {v:.1f} us is outside the safe limits "
                                         f"[{lo:.1f}, {hi:.1f}] us")

    def contains(self, pattern: PulsePatternUs) -> bool:
        """True when :meth:`check` passes."""
        try:
            self.check(pattern)
        except UnsafePatternError:
            return False
        return True


# --------------------------------------------------------------------------
# The base-value table relative to the motion onset
# --------------------------------------------------------------------------

class BaseTable:
    """Base values of both stops (Eqs. 17-18), positions after the motion onset.

    ``relative``: :class:`LookupTable` of ``[t_p - onset, t_b]`` [s];
    ``onsets``: :class:`LookupTable` of the nominal onsets (``t_p`` fields:
    lift-off after switch-on, release after switch-off; ``t_b`` unused),
    used while no onset has been observed. Files: ``base_lut.json`` and
    ``base_lut.onset.json`` next to it (same for ``.npz``).
    """

    def __init__(self, relative: LookupTable, onsets: LookupTable) -> None:
        self.relative = relative
        self.onsets = onsets

    @staticmethod
    def onset_path(path: str | Path) -> Path:
        p = Path(path)
        return p.with_name(p.stem + ".onset" + p.suffix)

    @classmethod
    def load(cls, path: str | Path) -> "BaseTable":
        """Read both files; ValueError with one clear message if unreadable."""
        return cls(LookupTable.load(path), LookupTable.load(cls.onset_path(path)))

    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Write both files; returns their paths."""
        return self.relative.save(path), self.onsets.save(self.onset_path(path))

    def copy(self) -> "BaseTable":
        """An independent copy (each cylinder learns its own)."""
        def dup(t: LookupTable) -> LookupTable:
            return LookupTable(t.grid, t.values.copy(), source=t.source,
                               plant_hash=t.plant_hash, learning_rate=t.learning_rate,
                               max_deviation_s=t.max_deviation_s,
                               original_values=t.original_values.copy(),
                               n_learned=t.n_learned, created=t.created)
        return BaseTable(dup(self.relative), dup(self.onsets))

    def nominal_onset_s(self, op: tuple[float, float, float], stop: str) -> float:
        """Nominal motion onset [s] of ``stop`` at op = (U [V], p [bar], T [deg C])."""
        return float(self.onsets.lookup(*op, _table_stop(stop))[0])

    def calibrated_onset_s(self, op: tuple[float, float, float], stop: str) -> float:
        """:meth:`nominal_onset_s` in the calibrated table, before any learning [s]."""
        return float(self.onsets.lookup_original(*op, _table_stop(stop))[0])

    def onset_per_bar_s(self, op: tuple[float, float, float], stop: str,
                        dp_bar: float = 0.5) -> float:
        """Sensitivity of the calibrated onset of ``stop`` to the rail
        pressure at ``op`` [s/bar] (central difference of +-``dp_bar``).

        The gas force adds to the spring preload, so this is also the
        onset's sensitivity to a cylinder's preload scatter, the part of its
        onset offset that the coil resistance does not explain: measured
        over 24 injectors of the scatter, the offsets from the nominal
        plant at 10, 12 and 13.5 V scale as this sensitivity does (ratios
        1.64 and 0.77 against 12 V for the opening, 1.00 for the closing;
        residual < 2 us)."""
        u, p, t = op
        return (self.calibrated_onset_s((u, p + dp_bar, t), stop) -
                self.calibrated_onset_s((u, p - dp_bar, t), stop)) / (2.0 * dp_bar)

    def base_pattern(self, op: tuple[float, float, float], stop: str,
                     onset_s: float | None = None) -> np.ndarray:
        """Absolute base pattern ``[t_p, t_b]`` [s] of ``stop`` at ``op``,
        after ``onset_s`` [s] (observed) or the nominal onset."""
        rel = self.relative.lookup(*op, _table_stop(stop))
        on = self.nominal_onset_s(op, stop) if onset_s is None else onset_s
        return np.array([rel[0] + on, rel[1]])

    def learn(self, op: tuple[float, float, float], stop: str, y_s: Vector,
              onset_s: float | None, fraction: float = 1.0) -> np.ndarray:
        """Write a converged absolute pattern ``y_s`` [s] back (as position
        after the onset): the table at ``op`` becomes the calibrated value
        plus ``fraction`` of the way to it (so repeated learning at one
        point settles there, it does not creep further). Returns the new
        relative table value at ``op``."""
        on = self.nominal_onset_s(op, stop) if onset_s is None else onset_s
        rel = np.array([max(float(y_s[0]) - on, 0.0), float(y_s[1])])
        t = self.relative
        orig = t.lookup_original(*op, _table_stop(stop))
        target = np.maximum(orig + float(fraction) * (rel - orig), 0.0)
        # weight 1 / rate: the table at op moves all the way to the target.
        return t.learn(op, _table_stop(stop), target, 1.0 / t.learning_rate)


def _table_stop(stop: str) -> Stop:
    return Stop.OPENING if stop == "opening" else Stop.CLOSING


# --------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------

def _dfp_tuned() -> DFPConfig:
    """The optimisers' tuning for this injector (measured with
    scripts/bench_control.py; the DFP's own defaults are generic).

    - ``scale_s`` (5 us, 15 us): one unit of t_p and t_b. The energy valley
      is ~25 us wide across t_p and ~100 us along t_b, so a unit step
      changes W about equally in both, and the finite-difference probes
      (``fd_step`` 1 unit) stay well inside the basin.
    - ``initial_step`` 1 unit, ``max_step`` 3 units (15 us / 45 us): the
      table starts within ~20 us of the optimum and a cliff lies beyond it;
      the generic 10 units (100 us) let one line-search trial throw the
      brake past the cliff (W x10-x100).
    - ``spike_floor`` 3e-5: a measurement only counts as a spike above this
      (twice a typical optimum, W_best ~1.5e-5 with the debiased seat
      energy; the 1e-4 of the biased measurement let 10-30x hits pass).

    The energy near the optimum is skewed over the 0.5 % rail ripple: a
    brake a few us LATER (larger t_p) lets the needle hit (the expected
    energy is 1.4-1.7x W_best at +2 us, 6-11x at +5 us, but 1.2x at -2 us
    and 2.1x at -5 us; ``studies.metrics.expected_energy``). Hence, measured
    with scripts/bench_control.py (seed 0, held-out seed 1; numbers in
    the i13hold note):

    - ``fd_up_fraction`` (0.5, 1): the later t_p probe is half the earlier
      one (2.5 us / 5 us; the three-point formula takes unequal steps), and
      ``fd_step_range`` (0.5, 1): probes never grow past 5 us / 15 us (the
      adaptive step grew to 10 us / 30 us on the skewed noise; a +5 us
      probe cost 25-160x W_best on a table that was already late).
    - ``up_fraction`` (1/6, 1): a line-search step moves t_p later by at
      most 0.5 unit (2.5 us, the probe's reach), earlier by up to 3 units.
    - ``noise_rel`` 0.15, ``accept_sigmas`` 1: a gradient within the noise
      of 15 % of the level is not followed and a move away from the table
      (the incumbent) is kept only when it measured more than that noise
      lower; ``hold_confirm`` False: no probes at the hold's first learnt
      level; ``monitor`` k = 1 (the CUSUM reacts to rises of ~2 sigma, not
      the 1-sigma drifts that restarted holds that were right).
    - ``hold_offset`` (-0.3, 0): a search that moved holds 1.5 us earlier
      than its best measured point: single cycles are lowest ~2 us past the
      expected minimum (the ripple-free one, next to the cliff), where the
      settled patterns sat (median +1.5-2 us, settled/best up to 5.6).
    - ``cliff_accept_sigmas`` 2.5, ``cliff_reach_from_best``: a later t_p
      becomes the incumbent only when it measured 2.5 noise sigmas lower
      (not 1), and the later probe / step never reaches past the incumbent
      plus 2.5 us. Found at key-on (seed 0, cylinder 3, closing): a trial
      2.5 us later read 1.5 sigma low on the ~50 % closing noise (its true
      energy was 1.7x the table's), was kept, and the next +2.5 us probe
      from it hit the cliff twice (13-19x W_best). Measured with
      scripts/bench_control.py (numbers in the i13cliff note): the start
      closing's vs-table ratio 0.82 -> 0.93 (seed 0), 0.88 -> 1.03
      (seed 1); either rule alone fixed only one seed; 1.5, 2.0 and 3.0
      sigmas left the seed-0 warm-up closing at 0.89-0.90.
    """
    return DFPConfig(scale_s=(5e-6, 15e-6), initial_step=1.0, max_step=3.0, spike_floor=3e-5,
                     fd_step_range=(0.5, 1.0), fd_up_fraction=(0.5, 1.0),
                     up_fraction=(0.5 / 3.0, 1.0), noise_rel=0.15, accept_sigmas=1.0,
                     hold_confirm=False, monitor=MonitorConfig(k=1.0),
                     hold_offset=(-0.3, 0.0), cliff_accept_sigmas=2.5,
                     cliff_reach_from_best=True)


@dataclass(frozen=True)
class ChannelConfig:
    """Tuning of one cylinder's controller (sources in each field's comment).

    - ``dfp_open``/``dfp_close``: the two optimisers (see dfp.DFPConfig).
    - ``strategy``: the search strategy of both optimisers, by name
      (:data:`~ecu_emulator.controller.strategies.STRATEGIES`); a peer of
      the DFP takes its defaults with the DFP tuning's ``scale_s``,
      ``initial_step`` and ``max_step`` (the same units and step limits
      on the same landscape).
    - ``observer``/``temperature``: the observers' tuning.
    - ``window``: the Eq. 15/16 energy window (the plant's default, so both
      energies use the same window).
    - ``trust_radius_s``: after a (re)initialisation the optimiser stays
      within +-(40 us, 120 us) of the table's start in (t_p, t_b): the
      table is within ~20 us of a cylinder's optimum, and the energy
      landscape has cliffs beyond (assumption from the default injector's
      landscapes).
    - ``cliff_factor``, ``cliff_floor``: a measurement above
      ``cliff_factor * max(best W, cliff_floor)`` is a cliff hit and fences
      the trust box (see :meth:`CylinderController._fence`); 5 and 3e-5
      (ten times a typical debiased optimum; the 1e-4 of the biased
      measurement let trials of 10-30x W_best be tried again and again). ``fence_min_gap_s``: a fence never comes closer to the best
      point than half of this (2 us, 5 us).
    - ``learn``: write converged patterns back into the table;
      ``learn_fraction``: the table at that operating point becomes the
      calibrated value plus this fraction (0.8) of the way to the converged
      pattern. Not all the way: the converged pattern sits next to the
      cliff (the plain minimum), and a start there falls over it when the
      operating point has moved a little (scripts/bench_control.py, seed 0:
      with 1.0 one cylinder's first event on the revisit hit the cliff,
      W = 0.02, and the opening's reduction fell from ~160x to 13x; 0.8
      keeps every start in the basin on seeds 0-4 and, against 0.5, cuts
      the revisit's median cycles to 2 W_best from 5.5 to 2).
    - ``onset_learning``: weight per clean event with which the observed
      onset is learnt into this cylinder's onset table (0.2: the table
      follows within ~5 events; the onset jitters by ~1 us).
    - ``onset_clearance_s``: an event's onset counts only if that stop's
      brake started at least this long after it (20 us: the brake then
      cannot have moved it).
    - ``onset_probe_after``: after this many events in a row whose onset
      did not count (the brake came before it, or caught the needle again
      and delayed it), the next event fires that stop without a brake to
      see the onset (3). Without it a wrong expected onset can never be
      corrected: the brake it places keeps every later onset unclean
      (found at 10 V with a hot coil: the closing brake re-caught the
      needle for 150 cycles, W at the no-brake level).
    - ``first_event_brake``: the very first event fires the table's brakes
      (True, the default) when the key-on coil diagnostic
      (:meth:`CylinderController.key_on`) has measured the coil's
      resistance; without it, or with False, it fires no brake and the
      event is a pure onset measurement (logged). Measured
      (scripts/bench_control.py --quick, seed 0) before the key-on
      diagnostic existed: braked at the nominal onsets, the opening's first
      event cost 5-60x the energy of no brake at all (the coil-resistance
      scatter moves the lift-off by up to +-65 us at 12 V, which puts the
      brake past the cliff on the late side). With the resistance (the
      Eq. 14 equivalent temperature before the first event) the lift-off
      is predicted within +-15 us (sd 9 us over 24 injectors of the
      scatter; the closing's release within +-15 us, sd 9 us: the
      preload's share, which no resistance shows).
    - ``onset_margin_s``: (opening, closing) [s]: while a stop's onset is
      predicted, not seen (the first event after key-on; the first event
      at an operating point this cylinder has not visited, with the offset
      carried over), its brake fires this much EARLIER than the table's
      position after the predicted onset. The energy landscape is
      lopsided: measured on seed 0's injectors at 13.5 V, a brake 20-30 us
      late costs 2-80x the energy of no brake (the cliff), one 20-30 us
      early 0.01-0.9x (at 10 V both sides are steep). That event is not
      told to the optimiser (it did not ask for it); the onset seen behind
      it makes the next event's base. The first margin measured
      (scripts/bench_control.py --quick, seed 0, start, w_first/W_no_brake
      opening/closing): 0.86/0.31 without a margin, 0.31/0.035 with 5 us,
      0.10/0.016 with 15 us (the key-on prediction's sd is 9 us).
    - ``onset_width_factor``: (opening, closing): with the margin, the
      brake's width is this fraction of the table's: a shorter brake is much
      less sensitive to where it lands. The defaults of both fields were
      chosen on the EXPECTED cost of the first event after key-on over 40
      injectors of the scatter (Ecu seeds 0-9, real key-on, the true Eq. 15
      energy over the ripple), capped in the worst case: the cost is
      W/W_best (W_best the lowest over a 23 x 18 grid of margin and width,
      which is what the first event adds, divided by 40, to a 40-cycle
      mean_over_best), with an extra Gaussian placement jitter of 0-10 us
      for the noise on the measured supply and pressure. Opening, mean
      W/W_best (worst W/W_no_brake) at jitter 0 / 4 / 7 / 10 us: 15 us and
      0.7 (the earlier worst-case choice over 12 injectors) 27 / 29 / 35 /
      43 (0.31 / 0.34 / 0.38 / 0.44); 25 us and 0.8: 9.9 / 10.9 / 13.7 /
      19.0 (0.06 / 0.06 / 0.09 / 0.16). Closing: 15 us and 0.7: 39 / 39 /
      40 / 41 (0.06 at most; the shorter brake itself costs); 10 us and
      0.85: 10.8 / 11.8 / 15.0 / 19.7 (0.03 / 0.03 / 0.03 / 0.05). The
      late side is still the cliff (opening, worst of 32 injectors, no
      jitter): a brake 10 us later than the table's position costs up to
      2.2x / 3.8x / 14x W_no_brake at 0.7 / 0.8 / 1.0 of the width. The
      key-on prediction of the lift-off is within -12..+18 us on seeds
      0-9. Measured at the start point (12 V, 9.3 bar, 58.7 deg C) only.
    - ``onset_margin_rel``: at a reinitialisation to a point not known,
      the margin is this fraction of the carried onset's move from where it
      was last seen, at most ``onset_margin_s``. 0 by default, measured
      (scripts/bench_control.py --quick, seed 0, the first event at 10 V
      after 13.5 V, w_first/W_no_brake of the opening): 0.05 without a
      margin, 0.10 with 5 us, 0.50 with 15 us. With the onset table on
      0.5 V steps the carried onset is within ~2 us (at 10 V the landscape
      is steep on both sides, so a margin there only costs); a table with
      a known interpolation error would set it (0.06 of the move covered
      the old table's 10 us at 13.5 V).
    - ``known_point_tol``: (U [V], p [bar], T [K]): an operating point
      within this of one where the cylinder has seen a clean onset counts
      as known; there its learnt onset table is trusted and no margin is
      applied. Elsewhere, on a reinitialisation, the cylinder's onset offset
      from the calibrated table is carried over as an equivalent rail
      pressure (:meth:`BaseTable.onset_per_bar_s`): the learnt table alone
      carried only about a quarter of it from 12 V to 13.5 V.
    """

    dfp_open: DFPConfig = field(default_factory=_dfp_tuned)
    dfp_close: DFPConfig = field(default_factory=_dfp_tuned)
    strategy: str = "dfp"
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    temperature: TemperatureObserverConfig = field(default_factory=TemperatureObserverConfig)
    window: EnergyWindow = field(default_factory=EnergyWindow)
    trust_radius_s: tuple[float, float] = (40e-6, 120e-6)
    cliff_factor: float = 5.0
    cliff_floor: float = 3e-5
    fence_min_gap_s: tuple[float, float] = (2e-6, 5e-6)
    learn: bool = True
    learn_fraction: float = 0.8
    onset_clearance_s: float = 20e-6
    onset_probe_after: int = 3
    onset_learning: float = 0.2
    first_event_brake: bool = True
    onset_margin_s: tuple[float, float] = (25e-6, 10e-6)
    onset_margin_rel: float = 0.0
    onset_width_factor: tuple[float, float] = (0.8, 0.85)
    known_point_tol: tuple[float, float, float] = (0.3, 0.5, 10.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.learn_fraction <= 1.0:
            raise ValueError("learn_fraction must be in [0, 1]")
        check_strategy(self.strategy)


@dataclass(frozen=True)
class ChannelMeasurement:
    """What :meth:`CylinderController.measure` found in one event."""

    w_open: float                    #: Eq. 16 at the pole [-] (NaN: no valid reconstruction)
    w_close: float                   #: Eq. 16 at the seat [-]
    coil_temp_est_C: float           #: Eq. 14 estimate after this event
    u_supply_meas_V: float           #: mean of the supply channel over the event
    onset: MotionOnset               #: motion onsets seen in this event
    reconstruction: Reconstruction | None


@dataclass
class _StopState:
    """Book-keeping of one stop's optimiser (mutable, private)."""

    name: str
    opt: Strategy
    strategy: str = "dfp"                     #: the name of ``opt``'s strategy
    reason: ReinitReason = ReinitReason.STARTUP
    n_converged_seen: int = 0
    n_reinit_seen: int = 0
    reinit_flag: bool = False
    last_y: np.ndarray | None = None          #: offset asked this cycle [s]
    box_lo: np.ndarray = field(default_factory=lambda: np.zeros(2))   #: trust box of the offset [s]
    box_hi: np.ndarray = field(default_factory=lambda: np.ones(2))
    n_fences: int = 0
    n_guards: int = 0
    width_hold_s: float | None = None         #: the fixed width of the 1-D mode [s]
    n_unclean: int = 0                        #: events in a row without a usable onset
    probing: bool = False                     #: this cycle fires the stop without a brake
    margin_s: float = 0.0                     #: next event's brake this much early (onset predicted)
    margin_event: bool = False                #: this cycle fired with the margin (not told)
    n_probes: int = 0                         #: onset probes fired


# --------------------------------------------------------------------------
# The controller of one cylinder
# --------------------------------------------------------------------------

class CylinderController:
    """One injector's FPGA share: observers, two optimisers, table, modes.

    Parameters
    ----------
    cylinder : 1-based cylinder number (for reports).
    table : this cylinder's :class:`BaseTable` (it learns into it).
    limits : :class:`SafeLimits` of the current injection window.
    op_meas : measured operating point (U [V], p [bar], T [deg C]) for the
        first pattern, before any event was observed.
    nominal : the controller's nominal injector model (observer, Eq. 14).
    config : :class:`ChannelConfig`.
    mode : initial :class:`ControlMode`.
    """

    def __init__(self, cylinder: int, table: BaseTable, limits: SafeLimits,
                 op_meas: tuple[float, float, float],
                 nominal: InjectorParameters | None = None,
                 config: ChannelConfig | None = None,
                 mode: ControlMode = ControlMode.CLOSED_LOOP_2D,
                 temperature_bias_C: float = 0.0) -> None:
        self.cylinder = int(cylinder)
        self.config = config or ChannelConfig()
        self.nominal = nominal or default_injector()
        self.table = table
        self.limits = limits
        self._op: tuple[float, float, float] = (float(op_meas[0]), float(op_meas[1]),
                                                 float(op_meas[2]))
        self.autozero = AutoZero()
        self.temperature = TemperatureObserver(self.nominal.coil, self.config.temperature,
                                               initial_C=self._op[2], bias_C=temperature_bias_C)
        self.position = PositionObserver(self.nominal, self.config.observer)
        # Offset of this cylinder's observed onsets from the nominal ones [s]
        # and the last clean observations (median: one bad event cannot move it).
        self._onset_offset: dict[str, float | None] = {"opening": None, "closing": None}
        self._onset_hist: dict[str, deque] = {"opening": deque(maxlen=5),
                                              "closing": deque(maxlen=5)}
        # Where this cylinder has seen clean onsets (known points), and the
        # last one with its expected onset [s] there (what a
        # reinitialisation carries to a new point, see _carry_onset).
        self._visited: dict[str, deque] = {"opening": deque(maxlen=64),
                                           "closing": deque(maxlen=64)}
        self._seen: dict[str, tuple[float, tuple[float, float, float]] | None] = {
            "opening": None, "closing": None}
        self._mode = ControlMode(mode)
        self._manual: PulsePatternUs | None = None
        self._frozen = False              # safe state: optimisers frozen, table only
        self._last_pattern: PulsePatternUs | None = None
        self._n_events = 0                # events measured so far
        self._keyed_on = False            # the key-on coil diagnostic gave the resistance
        self._asked = False               # this cycle's pattern came from the optimisers
        self._stops: dict[str, _StopState] = {}
        for name, _, _ in STOPS:
            r = np.asarray(self.config.trust_radius_s, float)
            st = _StopState(name, None, box_lo=-r, box_hi=r)        # type: ignore[arg-type]
            self._new_optimiser(st, self.config.strategy)
            self._stops[name] = st
        self.n_learned = 0

    def _new_optimiser(self, st: _StopState, strategy: str) -> None:
        """Give ``st`` a fresh optimiser of ``strategy`` at the table's start
        (offset 0) in its current box; a peer of the DFP takes the DFP
        tuning's scale and step limits (see :class:`ChannelConfig`)."""
        dfp = self.config.dfp_open if st.name == "opening" else self.config.dfp_close
        st.opt = make_strategy(strategy, np.zeros(2), self._box(st.name, st),
                               mode=self._search_mode(), config=dfp, scale_s=dfp.scale_s,
                               initial_step=dfp.initial_step, max_step=dfp.max_step)
        st.strategy = strategy

    # -------------------------------------------------------------- state

    @property
    def mode(self) -> ControlMode:
        """Current control mode (the ECU-wide one unless overridden)."""
        return self._mode

    @property
    def manual(self) -> PulsePatternUs | None:
        """The manual override pattern, or None."""
        return self._manual

    @property
    def frozen(self) -> bool:
        """True in the ECU's safe state."""
        return self._frozen

    @property
    def op_measured(self) -> tuple[float, float, float]:
        """Last measured operating point (U [V], p [bar], T-estimate [deg C])."""
        return self._op

    def strategy(self, stop: str) -> str:
        """The name of the search strategy of ``stop`` ("opening"/"closing")."""
        return self._stops[stop].strategy

    def optimiser(self, stop: str) -> Strategy:
        """The optimiser (search strategy) of ``stop`` ("opening"/"closing"); it works on
        the offsets ``[dt_p, dt_b]`` [s] from the table's base values."""
        return self._stops[stop].opt

    def onset_s(self, stop: str) -> float:
        """Expected motion onset of ``stop`` [s] at the measured operating
        point: nominal onset plus this cylinder's learnt offset."""
        off = self._onset_offset[stop]
        return self.table.nominal_onset_s(self._op, stop) + (off if off is not None else 0.0)

    def _search_mode(self) -> SearchMode:
        return SearchMode.ONE_D if self._mode is ControlMode.CLOSED_LOOP_1D else SearchMode.TWO_D

    def base_pattern(self, stop: str) -> np.ndarray:
        """The table's base values ``[t_p,b, t_b,b]`` [s] (Eqs. 17-18) at the
        measured operating point and expected onset, clipped into the safe
        limits. They follow the operating point every cycle; the optimiser
        adds its fine tuning ``[dt_p, dt_b]`` on top."""
        return self.limits.clip(stop, self.table.base_pattern(self._op, stop, self.onset_s(stop)))

    def _table_start(self, stop: str) -> np.ndarray:
        return self.base_pattern(stop)

    def _optimising(self) -> bool:
        return (not self._frozen and self._manual is None and
                self._mode in (ControlMode.CLOSED_LOOP_2D, ControlMode.CLOSED_LOOP_1D))

    # ------------------------------------------------------------ pattern

    def next_pattern(self) -> PulsePatternUs:
        """Pattern [us] to fire in the coming cycle (asks the optimisers in
        closed loop). Always inside the safe limits."""
        self._asked = False
        if self._manual is not None and not self._frozen:
            pat = self._manual
        elif self._mode is ControlMode.OFF or (self._n_events == 0 and
                                                 self._unbraked_first_event() is not None):
            # No brake pulse (OFF, or a first event kept as a pure onset
            # measurement, see ChannelConfig.first_event_brake).
            if self._n_events == 0 and self._mode is not ControlMode.OFF:
                log.info("cyl%d: first event fired without brakes to observe the motion "
                         "onsets (%s)", self.cylinder, self._unbraked_first_event())
            pat = PulsePatternUs(self.limits.t_p_o[0] / US, 0.0, self.limits.t_p_c[0] / US, 0.0)
        elif self._n_events == 0:
            # The table's brakes after the onsets predicted from the key-on
            # resistance, early by the margin: the onsets are seen behind
            # them (see ChannelConfig.first_event_brake).
            pat = self._with_margins(self._table_start("opening"), self._table_start("closing"))
        elif self._frozen or self._mode is ControlMode.TABLE_ONLY:
            yo, yc = self._table_start("opening"), self._table_start("closing")
            pat = self._onset_probes(self._with_margins(yo, yc))
        else:
            # Eqs. 17-18: t = t_b(table, now) + dt(optimiser).
            do = self._stops["opening"].opt.ask()
            dc = self._stops["closing"].opt.ask()
            self._stops["opening"].last_y = np.array(do, float)
            self._stops["closing"].last_y = np.array(dc, float)
            yo, yc = self.base_pattern("opening") + do, self.base_pattern("closing") + dc
            if self._mode is ControlMode.CLOSED_LOOP_1D:
                # The paper's 1-D mode: only the position moves, the width
                # stays where it was when the mode began.
                yo[1] = self._hold_width("opening", yo[1])
                yc[1] = self._hold_width("closing", yc[1])
            pat = self._onset_probes(self._with_margins(yo, yc))
            self._asked = True
        pat = self._clip_pattern(pat)
        self.limits.check(pat)           # never fire outside the box
        self._last_pattern = pat
        return pat

    def _unbraked_first_event(self) -> str | None:
        """Why the first event must fire without brakes, or None when it is
        braked (see ChannelConfig.first_event_brake)."""
        if not self.config.first_event_brake:
            return "ChannelConfig.first_event_brake is off"
        if not self._keyed_on:
            return ("no key-on coil diagnostic: without the coil's resistance the onset is "
                    "off by up to +-65 us, and a brake that late hits the cliff")
        return None

    def _with_margins(self, yo: Vector, yc: Vector) -> PulsePatternUs:
        """The pattern ``yo``, ``yc`` [s] with each stop whose onset is only
        predicted (``margin_s`` > 0) braked that much earlier and shorter
        (``onset_width_factor``); such a stop's energy is not told to its
        optimiser (see ChannelConfig.onset_margin_s)."""
        y = {"opening": np.array(yo, float), "closing": np.array(yc, float)}
        for name, st in self._stops.items():
            st.margin_event = st.margin_s > 0.0
            if st.margin_event:
                y[name][0] -= st.margin_s
                y[name][1] *= self.config.onset_width_factor[STOP_INDEX[name]]
        return _pattern_us(y["opening"], y["closing"])

    def _onset_probes(self, pat: PulsePatternUs) -> PulsePatternUs:
        """``pat`` without the brake of each stop whose onset has not been
        seen for ``onset_probe_after`` events (see ChannelConfig)."""
        n = self.config.onset_probe_after
        for name, st in self._stops.items():
            st.probing = n > 0 and st.n_unclean >= n
            if st.probing:
                st.n_probes += 1
                log.info("cyl%d %s: fired without a brake to observe the motion onset "
                         "(%d events in a row without a clean onset behind the brake)",
                         self.cylinder, name, st.n_unclean)
                if name == "opening":
                    pat = PulsePatternUs(self.limits.t_p_o[0] / US, 0.0, pat.t_p_c_us, pat.t_b_c_us)
                else:
                    pat = PulsePatternUs(pat.t_p_o_us, pat.t_b_o_us, self.limits.t_p_c[0] / US, 0.0)
        return pat

    def _hold_width(self, stop: str, width_s: float) -> float:
        st = self._stops[stop]
        if st.width_hold_s is None:
            st.width_hold_s = float(width_s)
        return st.width_hold_s

    def _clip_pattern(self, pat: PulsePatternUs) -> PulsePatternUs:
        yo = self.limits.clip("opening", (pat.t_p_o_us * US, pat.t_b_o_us * US))
        yc = self.limits.clip("closing", (pat.t_p_c_us * US, pat.t_b_c_us * US))
        return _pattern_us(yo, yc)

    # ------------------------------------------------------------ measure

    def key_on(self, event: SampledEvent) -> float | None:
        """Key-on coil diagnostic, before the first injection: ``event`` is
        a record of the coil driven by the sense stage alone (a current of
        ~80 mA, far below pull-in: the needle does not move), long enough
        for the current to settle (10 ms: the L/R time constant is ~0.4 ms).
        Its pre-trigger samples start the auto-zero; the settled coil
        voltage over current gives the coil's resistance, as the Eq. 14
        equivalent temperature (``KEY_ON_WINDOW_S`` of it, a longer average
        than an injection's), which the first event's onsets are predicted
        from. Returns that temperature [deg C], or None (nothing changed;
        the first event then fires without brakes) when the current did not
        settle."""
        ev = self.autozero.apply(event)
        ss = find_steady_state(ev, KEY_ON_WINDOW_S, self.config.temperature.t_guard_s,
                               self.config.temperature.max_rel_change)
        if ss is None or not ss.i_A > 0:
            log.warning("cyl%d: key-on coil diagnostic: no settled current; the first event "
                        "fires without brakes", self.cylinder)
            return None
        theta = coil_temperature_C(ss.u_coil_V, ss.i_A, self.nominal.coil)      # Eq. 14
        self.temperature.seed(theta)
        self._op = (self._op[0], self._op[1], self.temperature.estimate_C)
        self._keyed_on = True
        for name, st in self._stops.items():
            st.margin_s = self.config.onset_margin_s[STOP_INDEX[name]]
        return theta

    def observe_operating_point(self, u_supply_V: float, p_gas_bar: float) -> None:
        """A reading of supply [V] and rail pressure [bar] between events
        (the coil temperature estimate stays: it needs an event)."""
        self._op = (float(u_supply_V), float(p_gas_bar), self._op[2])

    def measure(self, event: SampledEvent, p_gas_meas_bar: float) -> ChannelMeasurement:
        """Run the observers on this cycle's event, compute both Eq. 16
        energies and, in closed loop, tell each optimiser its energy.
        ``p_gas_meas_bar`` is the measured rail pressure of this cycle."""
        ev = self.autozero.apply(event)
        self.temperature.update(ev)
        t_est = self.temperature.estimate_C
        u_s = np.ascontiguousarray(ev.u_supply_V, dtype=float)
        u_meas = float(np_mean(u_s, 0, u_s.size))       # = np.mean, compiled
        rec: Reconstruction | None
        try:
            rec = self.position.reconstruct(ev, self.temperature.resistance_ohm,
                                            noise_var=self.autozero.noise_var)
            w_o = rec.bouncing_energy("pole", self.config.window)
            w_c = rec.bouncing_energy("seat", self.config.window)
            onset = motion_onset(rec.t_s, rec.lift_m, rec.stroke_m, rec.t_off_s)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            # A reconstruction that fails (e.g. a lost acquisition) is a
            # missing measurement: the optimisers ask the same pattern again.
            rec, w_o, w_c, onset = None, math.nan, math.nan, MotionOnset(None, None)
        if not (math.isfinite(w_o) and math.isfinite(w_c)):
            w_o = w_o if math.isfinite(w_o) else math.nan
            w_c = w_c if math.isfinite(w_c) else math.nan
        self._op = (u_meas, float(p_gas_meas_bar), t_est)
        pat = self._last_pattern
        self._update_onset("opening", onset.lift_off_s,
                           None if pat is None or pat.t_b_o_us <= 0 else pat.t_p_o_us * US)
        self._update_onset("closing", onset.release_s,
                           None if pat is None or pat.t_b_c_us <= 0 else pat.t_p_c_us * US)
        for st in self._stops.values():
            st.margin_s = 0.0          # one event: its onset (or the probes) take over
        self.tell_energies(w_o, w_c)
        return ChannelMeasurement(w_o, w_c, t_est, u_meas, onset, rec)

    def tell_energies(self, w_open: float, w_close: float) -> None:
        """Report this cycle's Eq. 16 energies to the optimisers (only when
        they gave this cycle's pattern; a non-finite energy makes them ask
        the same pattern again). Called by :meth:`measure`; public so the
        decision logic can be exercised with arbitrary energy sequences."""
        for st in self._stops.values():
            st.reinit_flag = False
        self._n_events += 1
        if self._n_events == 1 and self._mode in (ControlMode.CLOSED_LOOP_2D,
                                                  ControlMode.CLOSED_LOOP_1D):
            # The first event gave the onsets and the Eq. 14 temperature:
            # only now can the table place the brakes (pre-initialisation).
            self.reinit(ReinitReason.STARTUP)
        elif self._optimising() and self._asked:
            for name, w in (("opening", w_open), ("closing", w_close)):
                st = self._stops[name]
                if st.probing or st.margin_event:
                    # not the asked pattern: the optimiser asks it again
                    continue
                best_before = st.opt.best_W
                st.opt.tell(w)
                self._after_tell(st, w if math.isfinite(best_before) and
                                 w > self.config.cliff_factor *
                                 max(best_before, self.config.cliff_floor) else math.nan)
        self._asked = False

    def _update_onset(self, stop: str, value: float | None, brake_s: float | None) -> None:
        """Learn the onset offset from a clean event (``brake_s``: this
        stop's brake position in the event, None without a brake)."""
        st = self._stops[stop]
        if value is None or not math.isfinite(value) or (
                brake_s is not None and brake_s < value + self.config.onset_clearance_s):
            st.n_unclean += 1
            return
        st.n_unclean = 0
        hist = self._onset_hist[stop]
        # This cylinder's onsets are learnt into its own onset table too
        # (they depend on the operating point: a cylinder's offset from the
        # nominal onset is not the same at 10 V and 13.5 V), so a return to
        # an operating point expects the onset seen there.
        nominal = self.table.nominal_onset_s(self._op, stop)
        if self.config.onset_learning > 0:
            before = nominal
            self.table.onsets.learn(self._op, _table_stop(stop), (value, 0.0),
                                    self.config.onset_learning)
            # The offsets are relative to the table: where it moved, they
            # move back by as much, or the expected onset would count the
            # learnt part twice (overshooting by the learning weight).
            nominal = self.table.nominal_onset_s(self._op, stop)
            moved = nominal - before
            shifted = [v - moved for v in hist]
            hist.clear()
            hist.extend(shifted)
        hist.append(value - nominal)
        self._onset_offset[stop] = float(statistics.median(hist))   # = np.median, cheaper
        self._remember_point(stop)

    def _remember_point(self, stop: str) -> None:
        """After a clean onset: the operating point is known, and the
        expected onset's offset from the calibrated table is what a move to
        a new point carries (see ChannelConfig.known_point_tol)."""
        op = self._op
        self._seen[stop] = (self.onset_s(stop), op)
        visited = self._visited[stop]
        tol = self.config.known_point_tol
        half = (0.5 * tol[0], 0.5 * tol[1], 0.5 * tol[2])
        if not any(_near(v, op, half) for v in reversed(visited)):
            visited.append(op)

    def _known_point(self, stop: str) -> bool:
        """True when this cylinder has seen a clean onset of ``stop`` near
        the measured operating point."""
        tol = self.config.known_point_tol
        return any(_near(v, self._op, tol) for v in self._visited[stop])

    def _carry_onset(self, stop: str) -> None:
        """At a reinitialisation to a point not known: expect the onset at
        the calibrated table plus the offset seen at the last clean point,
        scaled by the table's pressure sensitivity there and here (the
        offset is mostly the preload's, which acts as a rail-pressure
        offset, :meth:`BaseTable.onset_per_bar_s`); the next event brakes
        early by a margin (ChannelConfig.onset_margin_rel)."""
        seen = self._seen[stop]
        if seen is None or self._known_point(stop):
            return
        on_seen, op_seen = seen
        # The calibrated table does not learn: its values at op_seen are
        # what they were when the onset was seen.
        dev_s = on_seen - self.table.calibrated_onset_s(op_seen, stop)
        per_bar_seen = self.table.onset_per_bar_s(op_seen, stop)
        per_bar = self.table.onset_per_bar_s(self._op, stop)
        ratio = per_bar / per_bar_seen if abs(per_bar_seen) > 1e-6 else 1.0
        if not 0.25 <= ratio <= 4.0:
            ratio = 1.0                    # a sign change or a clamped edge: no scaling
        expected = self.table.calibrated_onset_s(self._op, stop) + dev_s * ratio
        self._onset_offset[stop] = expected - self.table.nominal_onset_s(self._op, stop)
        self._stops[stop].margin_s = min(self.config.onset_margin_s[STOP_INDEX[stop]],
                                         self.config.onset_margin_rel * abs(expected - on_seen))

    def _after_tell(self, st: _StopState, w: float) -> None:
        """Cliff fence, learning on each new convergence; the DFP's own
        reinitialisation step (restart with C = I from the hold) is
        reported as REINIT."""
        opt = st.opt
        if self._cliff_guard(st, w):
            return
        self._fence(st, w)
        snap_conv = opt.n_converged
        if opt.n_reinit > st.n_reinit_seen:
            st.n_reinit_seen = opt.n_reinit
            st.reinit_flag = True
        if snap_conv > st.n_converged_seen:
            st.n_converged_seen = snap_conv
            if self.config.learn and math.isfinite(opt.best_W):
                base_old = self.base_pattern(st.name)
                y_abs = base_old + opt.best_y
                self.table.learn(self._op, st.name, y_abs, self.onset_s(st.name),
                                 self.config.learn_fraction)
                self.n_learned += 1
                # The base under the optimiser's offsets moved: re-express
                # them (and the trust box) so that the held pattern stays
                # where it converged. Left as they were, the next cycle would
                # fire base_new + best offset, past the optimum by the learnt
                # step (up to ~60 us: a cliff hit at full speed).
                delta = self.base_pattern(st.name) - base_old
                st.box_lo, st.box_hi = st.box_lo - delta, st.box_hi - delta
                opt.translate(delta, self._box(st.name, st))

    def _cliff_guard(self, st: _StopState, w_cliff: float) -> bool:
        """A cliff hit AT the best point itself (the held pattern) means the
        landscape moved under it (ramp, drift), not that a step went too
        far: restart at once from the table's base values (offset 0, the
        middle of the basin) instead of re-measuring the cliff for several
        cycles. Returns True when it restarted."""
        if not math.isfinite(w_cliff) or st.last_y is None:
            return False
        if not np.allclose(st.last_y, st.opt.best_y, rtol=0.0, atol=1e-9):
            return False
        if np.allclose(st.last_y, 0.0, rtol=0.0, atol=1e-9):
            return False               # already at the table's point: nothing safer
        st.opt.reset(np.zeros(2), mode=self._search_mode())
        st.n_reinit_seen = st.opt.n_reinit
        st.reinit_flag = True
        st.n_guards += 1
        return True

    def _fence(self, st: _StopState, w_cliff: float) -> None:
        """After a measurement far worse than the best (``w_cliff`` finite:
        the landscape's cliff, a brake too late or too long lets the needle
        hit at full speed or fall back), move the trust box's bound in each
        coordinate where the pattern was beyond the best point to halfway
        between them: the optimiser never goes that far again until the
        next reinitialisation (a step that made W much worse is taken back by
        the DFP itself; this keeps it from being tried again)."""
        if not math.isfinite(w_cliff) or st.last_y is None:
            return
        best = st.opt.best_y
        y = st.last_y
        lo, hi = st.box_lo.copy(), st.box_hi.copy()
        min_gap = np.array(self.config.fence_min_gap_s)
        for i in range(2):
            d = y[i] - best[i]
            if d > min_gap[i]:
                hi[i] = max(min(hi[i], best[i] + 0.5 * d), best[i] + 0.5 * min_gap[i])
            elif d < -min_gap[i]:
                lo[i] = min(max(lo[i], best[i] + 0.5 * d), best[i] - 0.5 * min_gap[i])
        if same_array(lo, st.box_lo) and same_array(hi, st.box_hi):
            return
        st.box_lo, st.box_hi = lo, hi
        st.n_fences += 1
        st.opt.set_bounds(self._box(st.name, st))

    def _box(self, name: str, st: _StopState) -> PatternBounds:
        """The optimiser's box of offsets: the trust box, within the safe
        limits around the current base values (the fired pattern is clipped
        into the safe limits again, as the base moves between cycles)."""
        safe = self.limits.bounds(name)
        base = self.base_pattern(name)
        lo = np.maximum(np.asarray(safe.lo) - base, st.box_lo)
        hi = np.minimum(np.asarray(safe.hi) - base, st.box_hi)
        hi = np.maximum(hi, lo)
        return PatternBounds((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))

    # -------------------------------------------------------------- control

    def reinit(self, reason: ReinitReason, stop: str | None = None) -> None:
        """Pre-initialisation step (section 5.2): restart the optimiser(s)
        of ``stop`` (None = both) from the table at the measured operating
        point; ``reason`` is reported until the next reinitialisation."""
        for name in self._stop_names(stop):
            st = self._stops[name]
            r = np.asarray(self.config.trust_radius_s, float)
            st.box_lo, st.box_hi = -r, r
            st.opt.set_bounds(self._box(name, st))
            st.opt.reset(np.zeros(2), mode=self._search_mode())
            st.width_hold_s = None
            # The onsets seen at the old operating point say little about
            # this cylinder's offset at the new one (at 10 V it differs from
            # 13.5 V by ~15 us): keep the last offset as the guess, but let
            # the first clean event here replace it. Left in the median, the
            # old values would move the base by that much over the next
            # three cycles, in the middle of the first gradient's probes.
            self._onset_hist[name].clear()
            self._carry_onset(name)
            st.reason = ReinitReason(reason)
            st.n_converged_seen = st.opt.n_converged
            st.n_reinit_seen = st.opt.n_reinit

    def set_strategy(self, strategy: str, stop: str | None = None) -> None:
        """Replace the optimiser(s) of ``stop`` (None = both) by fresh ones of
        ``strategy`` (a name of ``STRATEGIES``) and restart them from the
        table at the measured operating point as :meth:`reinit` does (reason
        BENCH_REQUEST): the old search's points say nothing a new kind of
        search could take over (a simplex, a GP's data, a DFP's Hessian
        estimate), and the table is the start every strategy is benchmarked
        from. ValueError (nothing changed) for an unknown name or stop."""
        check_strategy(strategy)
        names = self._stop_names(stop)
        for name in names:
            self._new_optimiser(self._stops[name], strategy)
        for name in names:
            self.reinit(ReinitReason.BENCH_REQUEST, name)

    def _stop_names(self, stop: str | None) -> list[str]:
        """The stops ``stop`` selects (None = both); ValueError for another name."""
        if stop is None:
            return [n for n, _, _ in STOPS]
        if stop not in self._stops:
            raise ValueError(f"stop must be 'opening', 'closing' or None (got {stop!r})")
        return [stop]

    def set_mode(self, mode: ControlMode) -> None:
        """Switch the control mode. Entering closed loop restarts the
        optimisers from the table (reason BENCH_REQUEST); 2-D <-> 1-D keeps
        the best point and switches the search (width held in 1-D)."""
        mode = ControlMode(mode)
        old = self._mode
        self._mode = mode
        closed = (ControlMode.CLOSED_LOOP_2D, ControlMode.CLOSED_LOOP_1D)
        if mode in closed and old in closed:
            for name, st in self._stops.items():
                if mode is ControlMode.CLOSED_LOOP_1D and old is not mode:
                    # hold the width of the best pattern found so far
                    st.width_hold_s = float(self.base_pattern(name)[1] + st.opt.best_y[1])
                elif mode is ControlMode.CLOSED_LOOP_2D:
                    st.width_hold_s = None
                st.opt.set_mode(self._search_mode())
        elif mode in closed:
            self.reinit(ReinitReason.BENCH_REQUEST)

    def set_manual(self, pattern: PulsePatternUs | None) -> None:
        """Manual override (``None`` releases it and restarts the
        optimisers from the table, reason BENCH_REQUEST). Raises
        :class:`UnsafePatternError` outside the safe limits."""
        if pattern is None:
            if self._manual is not None:
                self._manual = None
                if self._mode in (ControlMode.CLOSED_LOOP_2D, ControlMode.CLOSED_LOOP_1D):
                    self.reinit(ReinitReason.BENCH_REQUEST)
            return
        self.limits.check(pattern)
        self._manual = pattern

    def set_limits(self, limits: SafeLimits) -> None:
        """New injection window: new boxes for the optimisers (a manual
        pattern outside the new box is dropped)."""
        self.limits = limits
        for name, st in self._stops.items():
            st.opt.set_bounds(self._box(name, st))
        if self._manual is not None and not limits.contains(self._manual):
            self._manual = None

    def freeze(self) -> None:
        """Safe state: table-only patterns at the last measured operating
        point, optimisers frozen (not told, not asked)."""
        self._frozen = True

    def unfreeze(self) -> None:
        """Leave the safe state: optimisers restart from the table (reason FAULT)."""
        if self._frozen:
            self._frozen = False
            if self._mode in (ControlMode.CLOSED_LOOP_2D, ControlMode.CLOSED_LOOP_1D):
                self.reinit(ReinitReason.FAULT)

    # ------------------------------------------------------------- report

    def state(self, stop: str) -> OptimiserState:
        """The reported optimiser state of ``stop`` (DBC value table)."""
        st = self._stops[stop]
        if self._frozen:
            return OptimiserState.TABLE_ONLY
        if self._manual is not None:         # the override wins over every mode
            return OptimiserState.MANUAL
        if self._mode is ControlMode.TABLE_ONLY:
            return OptimiserState.TABLE_ONLY
        if self._mode is ControlMode.OFF:
            return OptimiserState.OFF
        if st.reinit_flag:
            return OptimiserState.REINIT
        s = st.opt.state
        if s is DFPState.PRE_INIT:
            return OptimiserState.PRE_INIT
        if s is DFPState.CONVERGED:
            return OptimiserState.CONVERGED
        if self._mode is ControlMode.CLOSED_LOOP_1D:
            return OptimiserState.ONE_D
        if s is DFPState.LINE_SEARCH:
            return OptimiserState.LINE_SEARCH
        return OptimiserState.GRADIENT      # GRADIENT and RECHECK both measure probes

    def iteration(self, stop: str) -> int:
        """Completed line minimisations since the last reinitialisation."""
        return self._stops[stop].opt.iteration

    def reinit_reason(self, stop: str) -> ReinitReason:
        """Reason of the last (re)initialisation of ``stop``."""
        return self._stops[stop].reason


def _near(a: tuple[float, float, float], b: tuple[float, float, float],
          tol: tuple[float, float, float]) -> bool:
    """Operating points ``a`` and ``b`` within ``tol`` in every coordinate."""
    return (abs(a[0] - b[0]) <= tol[0] and abs(a[1] - b[1]) <= tol[1] and
            abs(a[2] - b[2]) <= tol[2])


def _pattern_us(yo: Vector, yc: Vector) -> PulsePatternUs:
    return PulsePatternUs(float(yo[0]) / US, float(yo[1]) / US, float(yc[0]) / US,
                          float(yc[1]) / US)
