"""Measured event -> what the simulator needs: operating point, drive pattern, sample map.

A measurement records what happened at the coil terminals; the plant needs
the drive pattern that made it. The pattern is read from the ``drive``
column (state 1 = supply connected), or, where that column is absent, from
``u_coil_V`` being at the supply voltage. Supply pulses map onto the plant's
pattern (main pulse, opening brake = a gap inside it, closing brake = a
short pulse after it):

- one pulse: the main pulse;
- two pulses: an opening brake when the second pulse is the longer one
  (the main pulse resumes), else a closing brake;
- three pulses: opening and closing brake.

An edge lies between the last sample in the old state and the first in the
new one; it is put at the first sample in the new state (exact when the
drive switches synchronously with the acquisition, as the emulator and the
paper's FPGA do; otherwise up to one sample late).

A record that never switches off (a pull-in test) gets a main pulse a few
simulation steps longer than the record. Missing operating-point columns are
filled with stated assumptions (:attr:`EventSetup.notes`).

The voltage-driven model takes the recorded coil voltage while the supply is
connected, and, while it is off, either that voltage too (clamp, then open
circuit) or, where the off state is a sense stage, the stage itself as the
data show it (:func:`off_stage_from_data`: a source behind a resistor,
clamped). The recorded voltage cannot stand in for a sense stage: its
resistor feeds the current back within microseconds (a few us where
hysteresis makes the coil's incremental inductance small), faster than a
100 kHz record follows, and a flux error made there would persist (the coil's
own resistance alone damps it 5-50x slower).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ecu_emulator.plant import BrakePulse, DrivePattern, OperatingPoint

from .measurement import DRIVE_UNKNOWN, MeasuredEvent

#: Simulation rate for records that are not on a uniform grid [Hz].
DEFAULT_SIM_RATE_HZ = 100e3
#: Off-state samples within this of the lowest voltage count as clamped [V].
CLAMP_BAND_V = 0.5


@dataclass(frozen=True)
class OffStage:
    """The power stage's off state as the data show it: the coil sees ``u_sense_V``
    through ``r_sense_ohm``, never below ``-u_clamp_V`` (None: never clamped)."""

    u_sense_V: float
    r_sense_ohm: float
    u_clamp_V: float | None

    def as_changes(self, u_clamp_default_V: float) -> dict[str, float]:
        """The power-stage parameter changes that make the model's off state this one."""
        return {"power_stage.u_sense_V": self.u_sense_V, "power_stage.r_sense_ohm": self.r_sense_ohm,
                "power_stage.u_clamp_V": self.u_clamp_V if self.u_clamp_V is not None
                else u_clamp_default_V}

    def describe(self) -> str:
        clamp = f", clamped at -{self.u_clamp_V:.3g} V" if self.u_clamp_V is not None else ""
        return (f"off state read from the data as a sense stage: {self.u_sense_V:.3g} V "
                f"through {self.r_sense_ohm:.3g} ohm{clamp}")


def off_stage_from_data(u_V: np.ndarray, i_A: np.ndarray) -> OffStage | None:
    """The sense stage u = u_sense - r_sense i fitted to off-state samples (None if not one).

    The stage is fitted as i against u (the recorded voltage is the less noisy of
    the two) on the samples above the lowest voltage, then once more without the
    samples more than four scatters off its line (a sample clamped for part of an
    interval, a glitch: far from the others in u, each would tilt the line). The
    samples at the lowest voltage are the clamp when they sit above the stage's
    line by more than five times the fit's scatter (the clamp holds the voltage up
    where the resistor would pull it further down). None when the off state is no
    resistive source: too few samples, no spread in u, or a slope that is not a
    resistor.
    """
    u, i = np.asarray(u_V, float), np.asarray(i_A, float)
    if u.size < 10:
        return None
    u_min = float(u.min())
    band = u < u_min + CLAMP_BAND_V
    line = _sense_line(u[~band], i[~band])
    if line is None:
        return None
    u_sense, r_sense, scatter_V = line
    off_line = np.abs(u - (u_sense - r_sense * i)) > 4 * max(scatter_V, 1e-3)
    line = _sense_line(u[~band & ~off_line], i[~band & ~off_line]) or line
    u_sense, r_sense, scatter_V = line
    above = u[band] - (u_sense - r_sense * i[band])
    clamp = -u_min if (u_min < -2 * CLAMP_BAND_V
                       and float(np.median(above)) > 5 * max(scatter_V, 1e-3) + 0.05) else None
    return OffStage(u_sense, r_sense, clamp)


def _sense_line(u: np.ndarray, i: np.ndarray) -> tuple[float, float, float] | None:
    """(u_sense [V], r_sense [ohm], scatter [V]) of i = (u_sense - u) / r_sense, or None."""
    if u.size < 10 or np.ptp(u) < 0.1:
        return None
    slope, icept = np.polyfit(u, i, 1)
    if not slope < 0:
        return None
    r_sense, u_sense = -1.0 / slope, -icept / slope
    if not (0.1 <= r_sense <= 1e5 and 0.0 <= u_sense <= 100.0):
        return None
    scatter_V = r_sense * float(np.std(i - (icept + slope * u)))
    return float(u_sense), float(r_sense), scatter_V


class EventError(ValueError):
    """A measured event the model cannot be driven with (message names the event)."""


@dataclass(frozen=True)
class EventSetup:
    """One measured event, prepared for simulation and comparison.

    ``t_s``, ``i_A``, ``lift_m`` are the measured samples (lift NaN where not
    measured, None when not recorded at all). ``index`` maps each sample to
    the simulator's uniform grid (``sim_rate_hz``) or is None, then the
    prediction is interpolated. ``switch_off`` says whether the record holds
    the switch-off edge (and so a release and a closing).
    """

    number: int
    source: str
    t_s: np.ndarray
    i_A: np.ndarray
    lift_m: np.ndarray | None
    u_coil_V: np.ndarray
    op: OperatingPoint
    pattern: DrivePattern
    sense_stage: bool
    sim_rate_hz: float
    index: np.ndarray | None
    switch_off: bool
    temp_recorded: bool
    pressure_recorded: bool
    notes: tuple[str, ...] = field(default=())
    #: the recorded coil voltage as the voltage-driven model sees it: interval
    #: start times [s] from 0 and the voltage [V] on each interval
    drive_voltage: tuple[np.ndarray, np.ndarray] | None = None
    #: the off state's sense stage read from the data (None: the recorded voltage drives it)
    off_stage: OffStage | None = None
    #: per interval of ``drive_voltage``: True where the supply is off (there
    #: ``off_stage``, when known, drives the model instead of the recorded voltage)
    off_intervals: np.ndarray | None = None

    @property
    def has_lift(self) -> bool:
        return self.lift_m is not None and bool(np.isfinite(self.lift_m).any())

    @property
    def lift_mask(self) -> np.ndarray:
        """Samples with a measured lift."""
        if self.lift_m is None:
            return np.zeros(self.t_s.size, dtype=bool)
        return np.isfinite(self.lift_m)

    @property
    def t_off_s(self) -> float:
        return self.pattern.t_inj_s

    @property
    def label(self) -> str:
        return f"{self.source}#{self.number}"


def _runs(on: np.ndarray) -> list[tuple[int, int]]:
    """Index runs [a, b) where ``on`` is True."""
    d = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts = np.nonzero(d == 1)[0]
    ends = np.nonzero(d == -1)[0]
    return list(zip(starts.tolist(), ends.tolist(), strict=False))


def _uniform_index(t: np.ndarray) -> tuple[float, np.ndarray] | None:
    """(rate, sample index) when every sample time is k / rate for one rate, else None."""
    if t.size < 3 or t[0] < 0:
        return None
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    rate = round(1.0 / dt, 6)
    k = np.rint(t * rate)
    if np.max(np.abs(k / rate - t)) > 1e-3 / rate:
        return None
    return rate, k.astype(np.int64)


def interval_voltage(t: np.ndarray, u: np.ndarray,
                     edge_times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(interval start times from 0 [s], voltage on each interval [V]) of a recorded coil voltage.

    An interval that ends on a switching edge (``edge_times_s``: the edge lies at
    the first sample in the new state) keeps its left value; every other interval
    gets the mean of its two ends (the trapezoid rule for the flux integral: the
    sense stage's voltage follows the decaying current by several volts a sample).
    Only samples at t >= 0 count; the first interval starts at 0.
    """
    keep = t >= 0
    t, u = t[keep], u[keep]
    if t.size < 2:
        return np.zeros(1), u[:1].copy() if u.size else np.zeros(1)
    ends = t[1:]
    at_edge = np.zeros(ends.size, bool)
    if len(edge_times_s):
        k = np.searchsorted(ends, np.asarray(edge_times_s, float) - 1e-12)
        at_edge[k[k < ends.size]] = True
    uv = np.where(at_edge, u[:-1], 0.5 * (u[:-1] + u[1:]))
    ts = t[:-1].copy()
    ts[0] = 0.0
    return ts, uv


def setup_event(ev: MeasuredEvent, source: str = "", t_ref_C: float = 20.0) -> EventSetup:
    """Prepare one measured event (raises :class:`EventError` with the reason)."""
    label = f"{source}: event {ev.event}" if source else f"event {ev.event}"
    t = np.asarray(ev.time_s, dtype=float)
    if t.size < 10:
        raise EventError(f"{label}: {t.size} samples are too few to fit (need >= 10)")
    notes: list[str] = []
    grid = _uniform_index(t)
    if grid is None:
        sim_rate = DEFAULT_SIM_RATE_HZ
        min_step = float(np.min(np.diff(t)))
        notes.append(f"non-uniform sampling: simulated at {sim_rate / 1e3:.0f} kHz and "
                     f"interpolated (smallest step {min_step * 1e6:.3g} us)")
        index = None
    else:
        sim_rate, index = grid
        if sim_rate > 2e6:
            raise EventError(f"{label}: sample rate {sim_rate:.4g} Hz is above 2 MHz")
    dt_sim = 1.0 / sim_rate

    # --- which samples have the supply connected
    after = t >= 0
    if not after.any():
        raise EventError(f"{label}: no sample at or after the switch-on (time_s >= 0)")
    u_sup_col = ev.u_supply_V
    drive = ev.drive
    if drive is not None and np.any(drive[after] == DRIVE_UNKNOWN):
        drive = None
        notes.append("drive column has empty cells: drive pattern read from u_coil_V")
    if drive is not None:
        on = drive == 1
        off_states = set(np.unique(drive[after & ~on]).tolist())
        sense = 2 in off_states
        if sense and 0 in off_states:
            # off (clamp) while the sense stage is configured happens only where
            # the sense path is clamped; the state that dominates decides
            sense = np.count_nonzero(drive == 2) >= np.count_nonzero(drive == 0)
    else:
        if u_sup_col is not None and np.isfinite(u_sup_col).any():
            u_ref = float(np.nanmedian(u_sup_col))
        else:
            u_ref = float(np.percentile(ev.u_coil_V[after], 95))
        tol = max(0.05 * abs(u_ref), 0.3)
        on = np.abs(ev.u_coil_V - u_ref) < tol
        i_end = float(np.median(ev.i_coil_A[-max(3, t.size // 50):]))
        sense = bool(i_end > 0.02 and not on[-1])
        notes.append("no drive column: drive pattern read from u_coil_V "
                     f"({'sense stage' if sense else 'clamp'} assumed while off)")
    on = on & after
    runs = _runs(on)
    if not runs:
        raise EventError(f"{label}: the supply is never connected (no drive 1 / u_coil at supply)")
    first = runs[0][0]
    if t[first] > 2 * dt_sim + 1e-12 and t[first] > 1e-6:
        raise EventError(f"{label}: the first supply pulse starts at {t[first] * 1e3:.4g} ms; "
                         "time_s must be 0 at the switch-on edge of the main pulse")

    def t_at(k: int) -> float:
        return float(t[k]) if k < t.size else float(t[-1]) + dt_sim

    starts = [0.0] + [t_at(a) for a, _ in runs[1:]]
    ends = [t_at(b) for _, b in runs]
    t_last = float(t[-1])
    switch_off = runs[-1][1] < t.size
    bo = bc = None
    if len(runs) == 1:
        t_inj = ends[0]
    elif len(runs) == 2:
        if (ends[1] - starts[1]) > (ends[0] - starts[0]):
            bo = BrakePulse(ends[0], starts[1] - ends[0])
            t_inj = ends[1]
        else:
            t_inj = ends[0]
            bc = BrakePulse(starts[1] - t_inj, ends[1] - starts[1])
    elif len(runs) == 3:
        bo = BrakePulse(ends[0], starts[1] - ends[0])
        t_inj = ends[1]
        bc = BrakePulse(starts[2] - t_inj, ends[2] - starts[2])
    else:
        raise EventError(f"{label}: {len(runs)} supply pulses; the plant's drive pattern has a "
                         "main pulse with at most one opening and one closing brake")
    if bc is not None and runs[-1][1] >= t.size:
        raise EventError(f"{label}: the record ends during the closing brake pulse")
    if not switch_off:
        notes.append("no switch-off in the record: release, fall and closing are not in the data")
        t_inj = t_last + 2 * dt_sim
    t_after = max(t_last - t_inj, 0.0) + 2 * dt_sim
    try:
        pattern = DrivePattern(t_inj_s=t_inj, brake_open=bo, brake_close=bc,
                               t_record_after_off_s=t_after)
    except ValueError as exc:
        raise EventError(f"{label}: drive pattern not representable: {exc}") from None

    # --- operating point
    if u_sup_col is not None and np.isfinite(u_sup_col).any():
        u_sup = float(np.nanmedian(u_sup_col))
    else:
        sel = on if on.any() else after
        u_sup = float(np.median(ev.u_coil_V[sel]))
        notes.append("supply voltage not recorded: taken as u_coil_V while the supply is connected")
    temp_recorded = ev.coil_temp_C is not None and bool(np.isfinite(ev.coil_temp_C).any())
    if temp_recorded:
        temp = float(np.nanmedian(ev.coil_temp_C))
    else:
        temp = float(t_ref_C)
        notes.append(f"coil temperature not recorded: resistance fitted at {temp:g} degC "
                     "(the copper law cannot be checked)")
    p_rec = ev.p_gas_bar is not None and bool(np.isfinite(ev.p_gas_bar).any())
    if p_rec:
        p_gas = float(np.nanmedian(ev.p_gas_bar))
    else:
        p_gas = 0.0
        notes.append("gas pressure not recorded: gas force taken as 0")
    try:
        op = OperatingPoint(u_supply_V=u_sup, p_gas_bar=p_gas, coil_temp_C=temp)
    except ValueError as exc:
        raise EventError(f"{label}: {exc}") from None

    lift = None
    if ev.lift_m is not None and np.isfinite(ev.lift_m).any():
        lift = np.asarray(ev.lift_m, dtype=float)
    u_coil = np.asarray(ev.u_coil_V, dtype=float)
    i_coil = np.asarray(ev.i_coil_A, dtype=float)
    off = after & ~on
    off_stage = off_stage_from_data(u_coil[off], i_coil[off]) if sense else None
    drive_voltage = interval_voltage(t, u_coil, pattern.edges(bool(sense))[0][1:])
    return EventSetup(
        drive_voltage=drive_voltage, off_stage=off_stage,
        off_intervals=off[after][:drive_voltage[0].size].copy(),
        number=ev.event, source=source, t_s=t, i_A=i_coil,
        lift_m=lift, u_coil_V=u_coil, op=op, pattern=pattern,
        sense_stage=bool(sense), sim_rate_hz=float(sim_rate), index=index, switch_off=switch_off,
        temp_recorded=temp_recorded, pressure_recorded=p_rec, notes=tuple(notes))
