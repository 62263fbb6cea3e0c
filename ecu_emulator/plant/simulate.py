"""Simulate injection events: the typed front of the compiled integrator.

``simulate_event`` runs one event, ``simulate_batch`` many (on all cores).
A ``Trace`` is sampled at 100 kHz by default (the paper's acquisition rate)
and carries the exact impact times and velocities.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from . import _kernel as k
from . import _trace_kernel as _tk
from .drive import DrivePattern
from .effects import Effect
from .energy import EnergyWindow, bouncing_energy
from .parameters import InjectorParameters, OperatingPoint

SAMPLE_RATE_HZ = 100e3      #: acquisition rate of the paper's FPGA board (section 6)
DT_FREE_S = 5e-6            #: RK4 step while the needle moves (accuracy: see tests/test_plant_accuracy.py)
DT_REST_S = 5e-6            #: RK4 step while it rests at a stop (only the smooth flux equation)


@dataclass(frozen=True)
class Impact:
    """One impact of the needle at a stop (Eq. 13)."""

    t_s: float
    v_before_m_s: float
    v_after_m_s: float
    stop: str            #: "pole" (upper stop, x = stroke) or "seat" (x = 0)


@dataclass(frozen=True)
class Trace:
    """Sampled record of one injection event (SI units)."""

    t_s: np.ndarray
    u_coil_V: np.ndarray
    i_coil_A: np.ndarray
    flux_Wb: np.ndarray          #: magnetic flux in the core (per turn)
    lift_m: np.ndarray
    velocity_m_s: np.ndarray
    drive: np.ndarray            #: power-stage state (DriveState)
    #: the stored impacts as rows (t [s], v before, v after [m/s], +1 pole / -1 seat);
    #: :attr:`impacts` is built from it when first asked for
    impact_table: np.ndarray
    n_impacts_total: int
    stroke_m: float
    pattern: DrivePattern
    operating_point: OperatingPoint
    resistance_ohm: float        #: coil + series resistance during the event
    effects: tuple[Effect, ...] = field(default=())

    @property
    def t_off_s(self) -> float:
        """Switch-off edge of the main pulse [s]."""
        return self.pattern.t_inj_s

    @cached_property
    def impacts(self) -> tuple[Impact, ...]:
        """The stored impacts in time order (built on first use: the ECU
        only asks for the first one per stop, see :meth:`first_impact`)."""
        return tuple(_impact(row) for row in self.impact_table.tolist())

    def impacts_at(self, stop: str) -> tuple[Impact, ...]:
        return tuple(im for im in self.impacts if im.stop == stop)

    def first_impact(self, stop: str) -> Impact | None:
        """First impact at ``stop`` in its phase (pole: opening, seat: after switch-off)."""
        if stop not in ("pole", "seat"):
            return None
        at_pole = stop == "pole"
        r = _tk.first_impact_row(self.impact_table, at_pole, 0.0 if at_pole else self.t_off_s)
        return _impact(self.impact_table[r].tolist()) if r >= 0 else None

    def bouncing_energy(self, stop: str, window: EnergyWindow | None = None) -> float:
        """Eq. 15 from the true lift, dimensionless (see energy.py)."""
        return bouncing_energy(self.t_s, self.lift_m, self.stroke_m, self.t_off_s, stop,
                               window or EnergyWindow())

    def summary(self, window: EnergyWindow | None = None) -> "TraceSummary":
        """Both stops' Eq. 15 energy, first-impact speed and rebound in one
        compiled call (what the ECU reports of the true needle each cycle)."""
        w = window or EnergyWindow()
        return TraceSummary(*_tk.trace_summary_kernel(
            self.t_s, self.lift_m, self.stroke_m, self.t_off_s, self.impact_table,
            w.t_window_s, w.t_deadline_open_s, w.t_deadline_close_s, w.arrival_tolerance).tolist())


class TraceSummary(NamedTuple):
    """:meth:`Trace.summary`: per stop the Eq. 15 energy [-]
    (``bouncing_energy``), the speed before its first impact in its phase
    [m/s] (``abs(first_impact(stop).v_before_m_s)``, 0 without one) and the
    largest rebound after that impact [m] (pole: until switch-off, seat:
    until the end of the record; 0 without an impact)."""

    w_pole: float
    w_seat: float
    v_impact_pole_m_s: float
    v_impact_seat_m_s: float
    rebound_pole_m: float
    rebound_seat_m: float


def _impact(row: list[float]) -> Impact:
    """One row of ``Trace.impact_table`` as an :class:`Impact`."""
    return Impact(row[0], row[1], row[2], "pole" if row[3] > 0 else "seat")


def pack_parameters(params: InjectorParameters, op: OperatingPoint,
                    effects: Iterable[Effect] = ()) -> np.ndarray:
    """The kernel's flat parameter vector for one event."""
    p = np.zeros(k.N_SLOTS)
    m, mech, ps = params.magnetic, params.mechanics, params.power_stage
    p[k.P_N_TURNS] = params.coil.n_turns
    p[k.P_R_COIL] = params.coil.resistance_ohm(op.coil_temp_C)
    p[k.P_U_SUPPLY] = op.u_supply_V
    p[k.P_P_GAS] = op.p_gas_bar
    p[k.P_L_CORE], p[k.P_A_CORE] = m.l_core_m, m.a_core_m2
    p[k.P_L_CASING], p[k.P_A_CASING] = m.l_casing_m, m.a_casing_m2
    p[k.P_L_PLUNGER], p[k.P_A_PLUNGER] = m.l_plunger_m, m.a_plunger_m2
    p[k.P_A_GAP], p[k.P_G_RESIDUAL] = m.a_gap_m2, m.g_residual_m
    p[k.P_STROKE] = mech.stroke_m
    p[k.P_MASS] = mech.mass_kg
    p[k.P_K_SPRING] = mech.k_spring_N_per_m
    p[k.P_F_PRELOAD] = mech.f_preload_N
    p[k.P_K_DAMPING] = mech.k_damping_Ns_per_m
    p[k.P_K_GAS] = mech.k_gas_N_per_bar
    p[k.P_K_RES_UPPER] = mech.k_res_upper
    p[k.P_K_RES_LOWER] = mech.k_res_lower
    p[k.P_V_STICK] = mech.v_stick_m_s
    p[k.P_U_CLAMP] = ps.u_clamp_V
    p[k.P_U_SENSE] = ps.u_sense_V
    p[k.P_R_SENSE] = ps.r_sense_ohm
    for effect in effects:
        effect.apply(p)
    return p


def bh_tables(params: InjectorParameters) -> tuple[np.ndarray, np.ndarray]:
    """Inverse B-H tables (core, casing, plunger) and their B extents for the kernel."""
    curves = (params.magnetic.core, params.magnetic.casing, params.magnetic.plunger)
    return (np.ascontiguousarray(np.stack([c.inverse_table for c in curves])),
            np.array([c.b_max_T for c in curves]))


def _n_samples(pattern: DrivePattern, sample_rate_hz: float) -> int:
    return int(np.floor(pattern.t_end_s * sample_rate_hz + 1e-9)) + 1


def _to_trace(out: np.ndarray, imp: np.ndarray, n_imp: int, n: int, sample_dt: float,
              params: InjectorParameters, op: OperatingPoint, pattern: DrivePattern,
              effects: tuple[Effect, ...], resistance: float) -> Trace:
    # One transposed copy: each column becomes a contiguous row of it (one
    # copy instead of one strided copy per signal; the same numbers).
    cols = np.ascontiguousarray(out[:n].T)
    stored = min(n_imp, imp.shape[0])
    return Trace(
        t_s=np.arange(n) * sample_dt, u_coil_V=cols[k.OUT_U], i_coil_A=cols[k.OUT_I],
        flux_Wb=cols[k.OUT_PHI], lift_m=cols[k.OUT_X], velocity_m_s=cols[k.OUT_V],
        drive=cols[k.OUT_DRIVE].astype(np.int8), impact_table=imp[:stored].copy(), n_impacts_total=int(n_imp),
        stroke_m=params.mechanics.stroke_m, pattern=pattern, operating_point=op,
        resistance_ohm=resistance, effects=effects)


def simulate_event(params: InjectorParameters, op: OperatingPoint | None = None,
                   pattern: DrivePattern | None = None, effects: Iterable[Effect] = (),
                   sample_rate_hz: float = SAMPLE_RATE_HZ, dt_free_s: float = DT_FREE_S,
                   dt_rest_s: float = DT_REST_S) -> Trace:
    """Simulate one injection event from switch-on to the end of the record."""
    op = op or OperatingPoint()
    pattern = pattern or DrivePattern()
    effects = tuple(effects)
    p = pack_parameters(params, op, effects)
    bh, b_max = bh_tables(params)
    edge_t, edge_s = pattern.edges(params.power_stage.sense_stage)
    n = _n_samples(pattern, sample_rate_hz)
    sample_dt = 1.0 / sample_rate_hz
    out = np.zeros((n, k.N_OUT))
    imp = np.zeros((k.MAX_IMPACTS, 4))
    n_imp = k.simulate_kernel(p, bh, b_max, edge_t, edge_s, len(edge_t), n, sample_dt,
                              dt_free_s, dt_rest_s, out, imp)
    return _to_trace(out, imp, n_imp, n, sample_dt, params, op, pattern, effects, p[k.P_R_COIL])


def simulate_batch(params: InjectorParameters | Sequence[InjectorParameters],
                   ops: Sequence[OperatingPoint], patterns: DrivePattern | Sequence[DrivePattern],
                   effects: Iterable[Effect] = (), sample_rate_hz: float = SAMPLE_RATE_HZ,
                   dt_free_s: float = DT_FREE_S, dt_rest_s: float = DT_REST_S) -> list[Trace]:
    """Simulate many events on all cores; one ``Trace`` per operating point.

    ``params`` and ``patterns`` are either one value for all events or one per
    event. All events share the B-H curves of the first parameter set.
    """
    plist, pats = _per_event(params, patterns, len(ops))
    edges = [pat.edges(pp.power_stage.sense_stage) for pp, pat in zip(plist, pats)]
    return _run_batch(plist, ops, pats, edges, None, tuple(effects), sample_rate_hz, dt_free_s,
                      dt_rest_s)


def simulate_batch_driven(params: InjectorParameters | Sequence[InjectorParameters],
                          ops: Sequence[OperatingPoint],
                          patterns: DrivePattern | Sequence[DrivePattern],
                          voltages: Sequence[tuple[np.ndarray, np.ndarray]],
                          effects: Iterable[Effect] = (), sample_rate_hz: float = SAMPLE_RATE_HZ,
                          dt_free_s: float = DT_FREE_S,
                          dt_rest_s: float = DT_REST_S,
                          sense_intervals: Sequence[np.ndarray | None] | None = None) -> list[Trace]:
    """The voltage-driven mode: each event's coil sees a recorded terminal voltage.

    ``voltages[e] = (t_s, u_V)``: the voltage is ``u_V[j]`` from ``t_s[j]`` to
    ``t_s[j + 1]`` (``t_s[0]`` = 0, increasing), as the paper's flux observer
    integrates the measured coil voltage. The power stage's parameters play no
    part, except that a negative voltage drives no negative current (the clamp
    diode blocks), and on the intervals where ``sense_intervals[e][j]`` is True:
    there the power stage's sense stage drives the coil (``u_sense_V`` through
    ``r_sense_ohm``, clamped at ``-u_clamp_V``; drive state 2), as in
    :func:`simulate_batch`. The pattern only gives the record length and the
    switch-off time (``Trace.t_off_s``). Results of :func:`simulate_batch` are
    unchanged by this mode (it is a separate entry point of the same integrator).
    """
    plist, pats = _per_event(params, patterns, len(ops))
    if len(voltages) != len(ops):
        raise ValueError("voltages must be one (t_s, u_V) pair per operating point")
    if sense_intervals is not None and len(sense_intervals) != len(ops):
        raise ValueError("sense_intervals must be one mask (or None) per operating point")
    edges, volts = [], []
    for e, (t, u) in enumerate(voltages):
        t = np.asarray(t, float)
        u = np.asarray(u, float)
        if t.ndim != 1 or t.shape != u.shape or t.size < 1 or t[0] != 0.0:
            raise ValueError("a recorded voltage needs equal-length 1-D t_s and u_V from t_s = 0")
        if np.any(np.diff(t) <= 0) or not np.all(np.isfinite(u)):
            raise ValueError("recorded voltage: t_s must increase and u_V be finite")
        states = np.full(t.size, k.RECORDED, dtype=np.int64)
        mask = None if sense_intervals is None else sense_intervals[e]
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != t.shape:
                raise ValueError("a sense-interval mask needs one entry per recorded interval")
            states[mask] = 2
        edges.append((t, states))
        volts.append(u)
    return _run_batch(plist, ops, pats, edges, volts, tuple(effects), sample_rate_hz, dt_free_s,
                      dt_rest_s)


def _per_event(params, patterns, n_ev: int) -> tuple[list, list]:
    # list/tuple answered before the abstract-class check, which costs
    # microseconds (isinstance inline, so that the types narrow).
    plist = (list(params) if isinstance(params, (list, tuple)) or isinstance(params, Sequence)
             else [params] * n_ev)
    pats = (list(patterns) if isinstance(patterns, (list, tuple)) or isinstance(patterns, Sequence)
            else [patterns] * n_ev)
    if len(plist) != n_ev or len(pats) != n_ev:
        raise ValueError("params and patterns must be one value or one per operating point")
    return plist, pats


def _run_batch(plist, ops, pats, edges, volts, effects, sample_rate_hz, dt_free_s,
               dt_rest_s) -> list[Trace]:
    """One parallel kernel call for events with their edges (and edge voltages, or None)."""
    n_ev = len(ops)
    if n_ev == 0:
        return []
    sample_dt = 1.0 / sample_rate_hz
    P = np.stack([pack_parameters(pp, op, effects) for pp, op in zip(plist, ops)])
    resistance = P[:, k.P_R_COIL].copy()
    bh, b_max = bh_tables(plist[0])
    max_edges = max(len(t) for t, _ in edges)
    edge_t = np.full((n_ev, max_edges), 1e30)
    edge_s = np.zeros((n_ev, max_edges), dtype=np.int64)
    edge_u = np.zeros((n_ev, max_edges if volts is not None else 0))
    n_edges = np.zeros(n_ev, dtype=np.int64)
    for e, (t, s) in enumerate(edges):
        edge_t[e, :len(t)], edge_s[e, :len(s)], n_edges[e] = t, s, len(t)
        if volts is not None:
            edge_u[e, :len(t)] = volts[e]
    n_samples = np.array([_n_samples(pat, sample_rate_hz) for pat in pats], dtype=np.int64)
    # Uninitialised on purpose: the kernel writes every sample row of an
    # event, each event's impact count and its stored impacts, and only those
    # are read (zero-filling ~150 kB per call cost more than a kernel step).
    out = np.empty((n_ev, int(n_samples.max()), k.N_OUT))
    imp = np.empty((n_ev, k.MAX_IMPACTS, 4))
    n_imp = np.empty(n_ev, dtype=np.int64)
    k.simulate_batch_kernel(P, bh, b_max, edge_t, edge_s, edge_u, n_edges, n_samples, sample_dt,
                            dt_free_s, dt_rest_s, out, imp, n_imp)
    return [_to_trace(out[e], imp[e], int(n_imp[e]), int(n_samples[e]), sample_dt, plist[e],
                      ops[e], pats[e], effects, resistance[e]) for e in range(n_ev)]
