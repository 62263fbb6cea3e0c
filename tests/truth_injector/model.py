"""The truth injector's physics under ``scipy.integrate.solve_ivp``.

Written from the physics, not from ``ecu_emulator.plant`` (nothing imported,
other laws): a Froehlich-Kennelly B-H law, a circuit of iron path + parasitic
gap + working gap (+ optional leakage across the gap), a driver modelled as a
source with internal resistance per state and a symmetric Zener clamp, and a
needle with restitution impacts located by ``solve_ivp`` events.

State ``y = [phi, x, v, play, E_in, E_R, E_eddy, E_mech]``:

- ``phi`` [Wb]: flux in the iron (one turn); the coil's flux linkage is ``N phi``;
- ``x`` [m], ``v`` [m/s]: lift and velocity of the needle;
- ``play`` [T]: the play operator's output (hysteresis), ``|B - play| <= width``;
- energies [J] integrated along: electrical input ``u i``, copper loss
  ``R i^2``, eddy loss ``G phi'^2`` and the work of the magnetic force ``F v``.

Electrical equations: ``u = R i + N phi'`` (coil), ``N i = Theta(phi, x, play) +
G phi'`` (MMF balance with the eddy secondary), ``u = U_src - R_src i`` clipped
to ``+-u_clamp`` (driver). These are linear in ``(i, phi')`` at fixed state, so
they are solved in closed form. Force: the Maxwell pull of the gap flux,
``phi_gap^2 / (2 mu0 A_pole)`` (equal to the virtual work at constant flux).

The needle is in one of three modes: ``free``, resting on the ``seat``, or
resting at the ``pole``. Terminal events end an integration piece at an impact
(the rebound is ``-e v``) and at the moment the net force on a resting needle
turns away from its stop; every drive edge starts a new piece too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import quad, solve_ivp

from .parameters import MU0, EventSpec, Steel, TruthInjector

N_STATE = 8
PHI, X, V, PLAY, E_IN, E_R, E_EDDY, E_MECH = range(N_STATE)
_PLAY_SMOOTH = 0.05  # fraction of the play width over which the play operator engages
_RTOL = 1e-7
_ATOL = np.array([1e-12, 1e-11, 1e-7, 1e-8, 1e-8, 1e-8, 1e-8, 1e-8])


# --------------------------------------------------------------------------- B-H law


def h_of_b(steel: Steel, b: float) -> float:
    """Field strength [A/m] at flux density ``b`` [T] (exact inverse of the law)."""
    a, bb, s = steel.a, steel.b, abs(b)
    beta = 1.0 + MU0 * a - bb * s
    disc = math.sqrt(beta * beta + 4.0 * MU0 * a * bb * s)
    # Two algebraically equal roots; each is free of cancellation on its side.
    h = 2.0 * a * s / (beta + disc) if beta >= 0.0 else (disc - beta) / (2.0 * MU0 * bb)
    return math.copysign(h, b)


def b_of_h(steel: Steel, h: float) -> float:
    """Flux density [T] at field strength ``h`` [A/m] (the law itself)."""
    return h / (steel.a + steel.b * abs(h)) + MU0 * h


def dh_db(steel: Steel, b: float) -> float:
    """Differential reluctivity dH/dB [A/(m T)] at ``b``."""
    h = abs(h_of_b(steel, b))
    denom = steel.a + steel.b * h
    return 1.0 / (steel.a / (denom * denom) + MU0)


def iron_energy_density(steel: Steel, b: float) -> float:
    """Stored energy density ``int_0^B H dB`` [J/m^3] of the anhysteretic law."""
    return quad(lambda bb: h_of_b(steel, bb), 0.0, b, limit=200)[0]


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Impact:
    """One impact: time [s], stop (``seat``/``pole``), velocities before/after [m/s]."""

    t_s: float
    stop: str
    v_before_m_s: float
    v_after_m_s: float


@dataclass
class TruthTrace:
    """Samples of one simulated event plus the exact impacts and mode changes."""

    t_s: np.ndarray
    i_A: np.ndarray
    u_coil_V: np.ndarray
    x_m: np.ndarray
    v_m_s: np.ndarray
    phi_Wb: np.ndarray
    drive: np.ndarray
    energy_J: dict[str, np.ndarray]
    spec: EventSpec
    impacts: list[Impact] = field(default_factory=list)
    t_open_s: float | None = None  #: first arrival at the pole
    t_closed_s: float | None = None  #: first arrival at the seat after the main pulse
    t_leave_seat_s: float | None = None
    n_pieces: int = 0

    @property
    def opened(self) -> bool:
        return self.t_open_s is not None

    @property
    def closed(self) -> bool:
        return self.t_closed_s is not None


# --------------------------------------------------------------------------- the model


class _Event:
    """Constants of one event and the right-hand side for one drive state and mode."""

    def __init__(self, inj: TruthInjector, spec: EventSpec):
        mag, mech, fx, ps = inj.magnetics, inj.mechanics, inj.effects, inj.power_stage
        self.inj, self.spec = inj, spec
        self.steel = mag.steel
        self.n = mag.n_turns
        self.a_fe, self.l_fe, self.a_pole = mag.a_iron_m2, mag.l_iron_m, mag.a_pole_m2
        self.r_fix = mag.g_parasitic_m / (MU0 * mag.a_iron_m2)
        self.g_res = mag.g_residual_m
        self.stroke = mech.stroke_m
        self.p_leak = fx.leakage_fraction * MU0 * mag.a_pole_m2 / (mag.g_residual_m + mech.stroke_m)
        self.r_coil = inj.coil.resistance_ohm(spec.temp_C)
        self.g_eddy = fx.eddy_conductance_S
        self.h_c, self.play_w = fx.hysteresis_A_per_m, fx.hysteresis_play_T
        self.mech = mech
        self.f_gas0 = mech.k_gas_N_per_bar * spec.p_gas_bar
        self.gas_c = fx.gas_lift_fraction
        self.f_adh, self.adh_range = fx.adhesion_N, fx.adhesion_range_m
        self.k_stop = fx.pole_stop_k_N_per_m
        self.d_stop = 2.0 * fx.pole_stop_zeta * math.sqrt(self.k_stop * mech.mass_kg)
        self.u_clamp = ps.u_clamp_V
        self.sources = {1: (spec.u_supply_V, ps.r_switch_ohm), 0: (0.0, ps.r_off_ohm),
                        2: (ps.u_sense_V, ps.r_sense_ohm)}

    # -- magnetic circuit

    def gap_permeance(self, x: float) -> float:
        # Below the residual gap only with an elastic stop (x > stroke); keep it positive.
        g = max(self.g_res + self.stroke - x, 0.05 * self.g_res)
        return MU0 * self.a_pole / g

    def mmf(self, phi: float, x: float, play: float) -> float:
        """Theta(phi, x, play) [A]: the MMF the circuit needs for flux ``phi``."""
        b = phi / self.a_fe
        h = h_of_b(self.steel, b)
        if self.h_c > 0.0:
            h += self.h_c * max(-1.0, min(1.0, (b - play) / self.play_w))
        return self.l_fe * h + phi * (self.r_fix + 1.0 / (self.gap_permeance(x) + self.p_leak))

    def force(self, phi: float, x: float) -> float:
        p_g = self.gap_permeance(x)
        phi_gap = phi * p_g / (p_g + self.p_leak)
        return phi_gap * phi_gap / (2.0 * MU0 * self.a_pole)

    def stored_energy(self, phi: float, x: float) -> float:
        """Magnetic energy [J] at constant x (anhysteretic part; for the balance)."""
        w_iron = self.a_fe * self.l_fe * iron_energy_density(self.steel, phi / self.a_fe)
        return w_iron + 0.5 * phi * phi * (self.r_fix + 1.0 / (self.gap_permeance(x) + self.p_leak))

    def electrical(self, state: int, theta: float) -> tuple[float, float, float]:
        """(i, u, phi') for drive ``state`` at MMF ``theta``."""
        n2, g, r = self.n * self.n, self.g_eddy, self.r_coil
        u_src, r_src = self.sources[state]
        i = (theta / self.n + g * u_src / n2) / (1.0 + g * (r + r_src) / n2)
        u = u_src - r_src * i
        if abs(u) > self.u_clamp:
            u = math.copysign(self.u_clamp, u)
            i = (theta / self.n + g * u / n2) / (1.0 + g * r / n2)
        return i, u, (u - r * i) / self.n

    # -- mechanics

    def net_force(self, phi: float, x: float, v: float) -> float:
        """Force toward the pole [N] on the needle."""
        m = self.mech
        f = self.force(phi, x) - m.preload_N - m.k_spring_N_per_m * x - m.damping_Ns_per_m * v
        f -= self.f_gas0 * (1.0 - self.gas_c * x / self.stroke)
        if self.f_adh > 0.0:
            f += self.f_adh * math.exp(-max(self.stroke - x, 0.0) / self.adh_range)
        if self.k_stop > 0.0 and x > self.stroke:
            f -= max(0.0, self.k_stop * (x - self.stroke) + self.d_stop * v)
        return f

    def rhs(self, state: int, mode: str):
        def f(_t, y):
            phi, x, v, play = y[PHI], y[X], y[V], y[PLAY]
            theta = self.mmf(phi, x, play)
            i, u, dphi = self.electrical(state, theta)
            dy = [dphi, 0.0, 0.0, 0.0, u * i, self.r_coil * i * i, self.g_eddy * dphi * dphi, 0.0]
            if self.h_c > 0.0:
                db = dphi / self.a_fe
                d = phi / self.a_fe - play
                if d * db > 0.0:
                    w = self.play_w
                    lam = min(1.0, max(0.0, (abs(d) - w * (1.0 - _PLAY_SMOOTH)) / (w * _PLAY_SMOOTH)))
                    dy[PLAY] = lam * db
            if mode == "free":
                dy[X] = v
                dy[V] = self.net_force(phi, x, v) / self.mech.mass_kg
                dy[E_MECH] = self.force(phi, x) * v
            return dy

        return f

    def events(self, mode: str) -> list:
        """Terminal events of a piece in ``mode``."""
        if mode == "free":
            def seat(_t, y):
                return y[X]
            seat.terminal, seat.direction = True, -1
            if self.k_stop > 0.0:
                return [seat]

            def pole(_t, y):
                return y[X] - self.stroke
            pole.terminal, pole.direction = True, 1
            return [seat, pole]
        sign = 1.0 if mode == "seat" else -1.0

        def leave(_t, y):
            return sign * self.net_force(y[PHI], y[X], 0.0)
        leave.terminal, leave.direction = True, 1
        return [leave]


def _settle(ev: _Event, mode: str, y: np.ndarray) -> str:
    """A resting needle whose net force points away from its stop is free."""
    if mode == "seat" and ev.net_force(y[PHI], 0.0, 0.0) > 0.0:
        return "free"
    if mode == "pole" and ev.net_force(y[PHI], ev.stroke, 0.0) < 0.0:
        return "free"
    return mode


def _impact(ev: _Event, stop: str, t: float, y: np.ndarray, impacts: list[Impact]) -> str:
    """Apply the restitution law at ``stop``; return the new mode."""
    m = ev.mech
    e = m.e_seat if stop == "seat" else m.e_pole
    v_before = float(y[V])
    v_after = -e * v_before
    y[X] = 0.0 if stop == "seat" else ev.stroke
    pushes_in = ev.net_force(y[PHI], y[X], 0.0) * (-1.0 if stop == "seat" else 1.0) >= 0.0
    mode = stop if abs(v_after) < m.v_rest_m_s and pushes_in else "free"
    y[V] = 0.0 if mode == stop else v_after
    impacts.append(Impact(t, stop, v_before, float(y[V])))
    return mode


def simulate(inj: TruthInjector, spec: EventSpec, sample_rate_hz: float = 100e3,
             t_sample_s: np.ndarray | None = None, method: str = "LSODA") -> TruthTrace:
    """Simulate one event of ``inj`` under ``spec``; samples at ``sample_rate_hz`` from 0.

    :param inj: the injector.
    :param spec: drive pattern and operating point.
    :param sample_rate_hz: uniform sampling when ``t_sample_s`` is None.
    :param t_sample_s: explicit, increasing sample times in ``[0, t_end]``.
    :param method: ``solve_ivp`` method (LSODA copes with the stiff off state).
    """
    ev = _Event(inj, spec)
    t_end = spec.t_end_s
    if t_sample_s is None:
        t_sample_s = np.arange(int(math.floor(t_end * sample_rate_hz + 1e-9)) + 1) / sample_rate_hz
    t_sample_s = np.asarray(t_sample_s, dtype=float)
    edges = ev_edges = spec.edges(inj.power_stage.sense_stage)
    bounds = [t for t, _ in ev_edges[1:]] + [t_end]
    y = np.zeros(N_STATE)
    mode = "seat"
    pieces: list[tuple[float, float, int, object]] = []
    impacts: list[Impact] = []
    trace_marks: dict[str, float | None] = {"open": None, "closed": None, "leave": None}
    for (t0, state), t1 in zip(edges, bounds):
        t = t0
        while t < t1:
            mode = _settle(ev, mode, y)
            if mode == "free" and trace_marks["leave"] is None:
                trace_marks["leave"] = t
            sol = solve_ivp(ev.rhs(state, mode), (t, t1), y, method=method, events=ev.events(mode),
                            dense_output=True, rtol=_RTOL, atol=_ATOL)
            if sol.status < 0:
                raise RuntimeError(f"solve_ivp failed at t = {t!r} s: {sol.message}")
            pieces.append((t, float(sol.t[-1]), state, sol.sol))
            y = np.array(sol.y[:, -1], dtype=float)
            t = float(sol.t[-1])
            if sol.status == 1:  # a terminal event
                which = next(k for k, te in enumerate(sol.t_events) if te.size)
                if mode == "free":
                    stop = "seat" if which == 0 else "pole"
                    mode = _impact(ev, stop, t, y, impacts)
                    if stop == "pole" and trace_marks["open"] is None:
                        trace_marks["open"] = t
                    if stop == "seat" and t >= spec.t_inj_s and trace_marks["closed"] is None:
                        trace_marks["closed"] = t
                else:
                    mode = "free"
    if inj.effects.pole_stop_k_N_per_m > 0.0:
        trace_marks["open"] = _first_contact(pieces, ev.stroke)
    return _sample(ev, pieces, t_sample_s, impacts, trace_marks)


def _first_contact(pieces, stroke: float) -> float | None:
    """First time the needle reaches the (elastic) pole, from the dense output."""
    for t0, t1, _state, sol in pieces:
        if t1 <= t0:
            continue
        tt = np.linspace(t0, t1, 200)
        above = np.flatnonzero(sol(tt)[X] >= stroke)
        if above.size:
            return float(tt[above[0]])
    return None


def _sample(ev: _Event, pieces, t_s: np.ndarray, impacts, marks) -> TruthTrace:
    n = t_s.size
    ys = np.zeros((N_STATE, n))
    drive = np.zeros(n, dtype=np.int64)
    starts = np.array([p[0] for p in pieces])
    # The piece that holds each sample: the last one starting at or before it.
    idx = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(pieces) - 1)
    for k in np.unique(idx):
        sel = idx == k
        _t0, _t1, state, sol = pieces[k]
        ys[:, sel] = sol(t_s[sel])
        drive[sel] = state
    i = np.empty(n)
    u = np.empty(n)
    for j in range(n):
        theta = ev.mmf(ys[PHI, j], ys[X, j], ys[PLAY, j])
        i[j], u[j], _ = ev.electrical(int(drive[j]), theta)
    energy = {"in": ys[E_IN], "copper": ys[E_R], "eddy": ys[E_EDDY], "mech": ys[E_MECH]}
    return TruthTrace(t_s=t_s, i_A=i, u_coil_V=u, x_m=ys[X], v_m_s=ys[V], phi_Wb=ys[PHI], drive=drive,
                      energy_J=energy, spec=ev.spec, impacts=impacts, t_open_s=marks["open"], t_closed_s=marks["closed"],
                      t_leave_seat_s=marks["leave"], n_pieces=len(pieces))


def event_model(inj: TruthInjector, spec: EventSpec) -> _Event:
    """The per-event constants and laws (for tests: stored energy, forces, resistance)."""
    return _Event(inj, spec)
