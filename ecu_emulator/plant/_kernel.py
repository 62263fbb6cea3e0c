"""Compiled core of the plant: right-hand side, RK4 step with event location.

Everything here is numba-compiled and works on one flat float vector ``P``
per event (slots below) plus the inverse B-H tables. The public, typed API is
in ``simulate.py``; this module is its engine room.

State: magnetic flux Phi [Wb] (so the current is explicit, Eq. 7), lift x
[m], velocity v [m/s], a contact mode (free / resting on the seat / resting
at the pole) and the play-operator state of the optional hysteresis effect.

Accuracy comes from fixed RK4 steps that never straddle a discontinuity:
steps end on every drive edge and sample time, impacts are located inside a
step on the cubic Hermite interpolant of (x, v) and the step is redone up to
the impact, release from a stop is located on the net force.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit, prange

MU_0 = 4e-7 * math.pi

# Functions that are called (not inlined) in the inner loop and allocate
# nothing are compiled without numba's reference counting: the atomic
# incref/decref of their array arguments cost more than their arithmetic
# (measured: 2.6x more events per second). ``_nrt`` is a numba compiler flag
# without a public alias; the numba range is pinned in pyproject.toml.
NO_REFCOUNT: dict[str, Any] = {"_nrt": False}

# --- slots of the parameter vector P -------------------------------------
P_N_TURNS = 0
P_R_COIL = 1          # coil (+ series) resistance at this event [ohm]
P_U_SUPPLY = 2        # [V]
P_P_GAS = 3           # [bar]
P_L_CORE = 4
P_A_CORE = 5
P_L_CASING = 6
P_A_CASING = 7
P_L_PLUNGER = 8
P_A_PLUNGER = 9
P_A_GAP = 10
P_G_RESIDUAL = 11
P_STROKE = 12
P_MASS = 13
P_K_SPRING = 14
P_F_PRELOAD = 15
P_K_DAMPING = 16
P_K_GAS = 17          # [N/bar]
P_K_RES_UPPER = 18
P_K_RES_LOWER = 19
P_V_STICK = 20
P_U_CLAMP = 21
P_U_SENSE = 22
P_R_SENSE = 23
# Optional effects (0 = off); see effects.py for their meaning and units.
P_EDDY = 24           # eddy-current MMF per flux rate [A/(Wb/s)]
P_LEAK = 25           # leakage permeance relative to the full-stroke gap permeance [-]
P_HYST_MMF = 26       # coercive MMF of the play hysteron [A]
P_HYST_WIDTH = 27     # half-width of the play hysteron [Wb]
P_ADHESION = 28       # adhesion force at the pole stop [N]
P_GAS_LIFT = 29       # fraction of the gas force lost at full lift [-]
P_IMPACT = 30         # velocity dependence of restitution [-]
N_SLOTS = 31

#: drive state of the voltage-driven mode: the coil sees the recorded terminal
#: voltage (edge_u of each edge interval), not a modelled power stage
RECORDED = 3

# contact modes
FREE = 0
AT_SEAT = 1
AT_POLE = 2

# columns of the sampled output
OUT_U, OUT_I, OUT_PHI, OUT_X, OUT_V, OUT_DRIVE = 0, 1, 2, 3, 4, 5
N_OUT = 6
MAX_IMPACTS = 64
#: largest RK4 step as a fraction of the coil's local time constant
TAU_FRACTION = 0.3


# --- slots of the derived-constant vector D (computed once per event) -----
D_POS_CORE = 0        # table index per Wb of flux, core
D_POS_CASING = 1
D_POS_PLUNGER = 2
D_R_GAP_PER_M = 3     # gap reluctance per metre of gap [1/H/m]
D_LEAK_PER_R = 4      # P_LEAK / full-stroke gap reluctance
D_FORCE = 5           # 1 / (2 mu_0 A_gap)
D_INV_MASS = 6
D_INV_N = 7
D_INV_WIDTH = 8       # 1 / hysteron width
D_INV_STROKE = 9
N_DERIVED = 10


@njit(cache=True)
def derived_constants(P, bh, b_max):
    """Reciprocals and products the right-hand side needs at every call (no divisions there)."""
    d = np.zeros(N_DERIVED)
    n_tab = bh.shape[1] - 1
    d[D_POS_CORE] = n_tab / (b_max[0] * P[P_A_CORE])
    d[D_POS_CASING] = n_tab / (b_max[1] * P[P_A_CASING])
    d[D_POS_PLUNGER] = n_tab / (b_max[2] * P[P_A_PLUNGER])
    d[D_R_GAP_PER_M] = 1.0 / (MU_0 * P[P_A_GAP])
    d[D_LEAK_PER_R] = P[P_LEAK] / ((P[P_G_RESIDUAL] + P[P_STROKE]) * d[D_R_GAP_PER_M])
    d[D_FORCE] = 0.5 * d[D_R_GAP_PER_M]
    d[D_INV_MASS] = 1.0 / P[P_MASS]
    d[D_INV_N] = 1.0 / P[P_N_TURNS]
    d[D_INV_WIDTH] = 1.0 / P[P_HYST_WIDTH] if P[P_HYST_WIDTH] > 0.0 else 0.0
    d[D_INV_STROKE] = 1.0 / P[P_STROKE]
    return d


@njit(cache=True, inline="always")
def _h_of_phi(bh, b_max, m, pos_per_wb, phi):
    """H [A/m] of material m at flux phi from its uniform inverse table (odd in B)."""
    pos = abs(phi) * pos_per_wb
    n = bh.shape[1] - 1
    if pos >= n:
        h = bh[m, n] + (pos - n) * (b_max[m] / n) / MU_0    # saturated: dB/dH = mu_0
    else:
        j = int(pos)
        h = bh[m, j] + (pos - j) * (bh[m, j + 1] - bh[m, j])
    return h if phi >= 0 else -h


@njit(cache=True, inline="always")
def magnetics(P, D, bh, b_max, phi, x, play):
    """Static MMF [A] (Eq. 7 without eddy term) and gap-flux fraction at flux phi, lift x."""
    r_gap = (P[P_G_RESIDUAL] + P[P_STROKE] - x) * D[D_R_GAP_PER_M]       # Eq. 6
    frac_gap = 1.0
    if D[D_LEAK_PER_R] > 0.0:                       # leakage across the gap
        frac_gap = 1.0 / (1.0 + D[D_LEAK_PER_R] * r_gap)
    theta = phi * r_gap * frac_gap
    theta += P[P_L_CORE] * _h_of_phi(bh, b_max, 0, D[D_POS_CORE], phi)          # Eq. 3
    theta += P[P_L_CASING] * _h_of_phi(bh, b_max, 1, D[D_POS_CASING], phi)      # Eq. 4
    theta += P[P_L_PLUNGER] * _h_of_phi(bh, b_max, 2, D[D_POS_PLUNGER], phi)    # Eq. 5
    if D[D_INV_WIDTH] > 0.0:
        theta += P[P_HYST_MMF] * (phi - play) * D[D_INV_WIDTH]
    return theta, frac_gap


@njit(cache=True, inline="always")
def _dh_db(bh, b_max, m, pos_per_wb, phi):
    """Differential dH/dB [A/m/T] of material m at flux phi (slope of its table segment)."""
    pos = abs(phi) * pos_per_wb
    n = bh.shape[1] - 1
    if pos >= n:
        return 1.0 / MU_0
    j = int(pos)
    return (bh[m, j + 1] - bh[m, j]) * (n / b_max[m])


@njit(cache=True, **NO_REFCOUNT)
def electrical_time_constant(P, D, bh, b_max, drive, phi, x):
    """Local time constant of the flux equation, N^2 / (R dTheta/dPhi) [s].

    Deep in saturation the differential reluctance of the iron grows toward
    l / (mu_0 A) and the coil's time constant falls to a few microseconds;
    the integrator limits its step to a fraction of it.
    """
    r_gap = (P[P_G_RESIDUAL] + P[P_STROKE] - x) * D[D_R_GAP_PER_M]
    if D[D_LEAK_PER_R] > 0.0:
        r_gap = r_gap / (1.0 + D[D_LEAK_PER_R] * r_gap)
    dtheta = r_gap
    dtheta += P[P_L_CORE] * _dh_db(bh, b_max, 0, D[D_POS_CORE], phi) / P[P_A_CORE]
    dtheta += P[P_L_CASING] * _dh_db(bh, b_max, 1, D[D_POS_CASING], phi) / P[P_A_CASING]
    dtheta += P[P_L_PLUNGER] * _dh_db(bh, b_max, 2, D[D_POS_PLUNGER], phi) / P[P_A_PLUNGER]
    r_tot = P[P_R_COIL] + (P[P_R_SENSE] if drive == 2 else 0.0)
    n = P[P_N_TURNS]
    return (n * n + r_tot * P[P_EDDY]) / (r_tot * dtheta)


@njit(cache=True, inline="always")
def electrics(P, D, drive, theta0):
    """Flux rate [Wb/s], coil current [A] and terminal voltage [V] (Eq. 2).

    With eddy currents the coil MMF is theta0 + k_e dPhi/dt, which keeps the
    equations explicit: both are linear in dPhi/dt.
    """
    n = P[P_N_TURNS]
    inv_n = D[D_INV_N]
    ke = P[P_EDDY]
    r = P[P_R_COIL]
    if drive == 1 or drive == RECORDED:
        # RECORDED: P_U_SUPPLY holds the recorded terminal voltage of this interval
        u_src, r_tot = P[P_U_SUPPLY], r
    elif drive == 2:
        u_src, r_tot = P[P_U_SENSE], r + P[P_R_SENSE]
    else:
        u_src, r_tot = -P[P_U_CLAMP], r
    if ke > 0.0:
        dphi = (u_src - r_tot * theta0 * inv_n) / (n + r_tot * ke * inv_n)
    else:
        dphi = (u_src - r_tot * theta0 * inv_n) * inv_n
    i = (theta0 + ke * dphi) * inv_n
    if drive == 1:
        u = u_src
    elif drive == RECORDED:
        u = u_src
        if u_src < 0.0 and i <= 0.0:   # a negative terminal voltage with no current: the
            dphi = 0.0                 # clamp diode blocks (open circuit, flux held)
            i = 0.0
    elif drive == 2:
        u = u_src - P[P_R_SENSE] * i
        if u < -P[P_U_CLAMP]:     # sense resistor would demand more: the clamp conducts
            u = -P[P_U_CLAMP]
            dphi = (u - r * theta0 * inv_n) / (n + r * ke * inv_n)
            i = (theta0 + ke * dphi) * inv_n
    else:
        u = u_src
        if i <= 0.0:              # clamp diode blocks: open circuit, flux held
            dphi = 0.0
            i = 0.0
            u = 0.0
    return dphi, i, u


@njit(cache=True, inline="always")
def static_force(P, D, phi, x, frac_gap):
    """Net force on the needle without damping [N], positive toward open (Eqs. 10-12)."""
    phi_gap = phi * frac_gap
    f_mag = phi_gap * phi_gap * D[D_FORCE]                                       # Eq. 10
    f_gas = P[P_K_GAS] * P[P_P_GAS] * (1.0 - P[P_GAS_LIFT] * x * D[D_INV_STROKE])  # Eq. 11
    return f_mag - P[P_K_SPRING] * x - P[P_F_PRELOAD] - f_gas


@njit(cache=True, inline="always")
def net_force(P, D, phi, x):
    """Static net force [N] at flux phi and lift x, without the B-H look-ups (Eqs. 10-12)."""
    frac_gap = 1.0
    if D[D_LEAK_PER_R] > 0.0:
        frac_gap = 1.0 / (1.0 + D[D_LEAK_PER_R] * (P[P_G_RESIDUAL] + P[P_STROKE] - x)
                          * D[D_R_GAP_PER_M])
    return static_force(P, D, phi, x, frac_gap)


@njit(cache=True, inline="always")
def derivatives(P, D, bh, b_max, drive, mode, play, phi, x, v):
    """(dPhi/dt, dx/dt, dv/dt, i, u, static net force) at one state (Eqs. 2, 7, 12)."""
    theta0, frac = magnetics(P, D, bh, b_max, phi, x, play)
    dphi, i, u = electrics(P, D, drive, theta0)
    f = static_force(P, D, phi, x, frac)
    if mode == FREE:
        return dphi, v, (f - P[P_K_DAMPING] * v) * D[D_INV_MASS], i, u, f
    return dphi, 0.0, 0.0, i, u, f


@njit(cache=True, **NO_REFCOUNT)
def _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, h):
    k1p, k1x, k1v, _, _, _ = derivatives(P, D, bh, b_max, drive, mode, play, phi, x, v)
    k2p, k2x, k2v, _, _, _ = derivatives(P, D, bh, b_max, drive, mode, play,
                                         phi + 0.5 * h * k1p, x + 0.5 * h * k1x, v + 0.5 * h * k1v)
    k3p, k3x, k3v, _, _, _ = derivatives(P, D, bh, b_max, drive, mode, play,
                                         phi + 0.5 * h * k2p, x + 0.5 * h * k2x, v + 0.5 * h * k2v)
    k4p, k4x, k4v, _, _, _ = derivatives(P, D, bh, b_max, drive, mode, play,
                                         phi + h * k3p, x + h * k3x, v + h * k3v)
    phi1 = phi + h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
    x1 = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
    v1 = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    if (drive == 0 or (drive == RECORDED and P[P_U_SUPPLY] < 0.0)) and phi1 < 0.0:
        # current reached zero inside the step
        phi1 = 0.0
    return phi1, x1, v1


@njit(cache=True)
def _update_play(P, play, phi):
    w = P[P_HYST_WIDTH]
    if w > 0.0:
        if phi - play > w:
            return phi - w
        if phi - play < -w:
            return phi + w
    return play


@njit(cache=True, **NO_REFCOUNT)
def release_margin(P, mode, f):
    """> 0 when the static force pulls the needle off the stop it rests on [N]."""
    if mode == AT_SEAT:
        return f
    return -f - P[P_ADHESION]     # at the pole: must overcome adhesion


@njit(cache=True, **NO_REFCOUNT)
def restitution(P, stop_is_pole, v_in):
    """Coefficient of restitution at an impact (Eq. 13, optional velocity law)."""
    k = P[P_K_RES_UPPER] if stop_is_pole else P[P_K_RES_LOWER]
    return k * (1.0 - P[P_IMPACT] * math.tanh(abs(v_in) / 1.0))


@njit(cache=True)
def _hermite(x0, v0, x1, v1, h, th):
    t2 = th * th
    t3 = t2 * th
    return ((2 * t3 - 3 * t2 + 1) * x0 + (t3 - 2 * t2 + th) * h * v0
            + (-2 * t3 + 3 * t2) * x1 + (t3 - t2) * h * v1)


@njit(cache=True)
def _hermite_crossing(x0, v0, x1, v1, h, level):
    """Fraction of the step where the Hermite interpolant of x first crosses ``level``.

    x1 lies beyond ``level``. When the step starts exactly at the stop (a
    rebound too weak to get away), the crossing sought is the return, so the
    bisection starts from the first point found inside.
    """
    outside = 1.0 if x1 > level else -1.0
    lo = 0.0
    if x0 == level:
        lo = -1.0
        for m in range(1, 16):                   # coarse scan, then ever closer to 0
            th = m / 16.0
            if (_hermite(x0, v0, x1, v1, h, th) - level) * outside < 0:
                lo = th
                break
        if lo < 0.0:
            th = 1.0 / 16.0
            for _ in range(30):
                th *= 0.5
                if (_hermite(x0, v0, x1, v1, h, th) - level) * outside < 0:
                    lo = th
                    break
        if lo < 0.0:
            return 0.0
    hi = 1.0
    for _ in range(48):
        th = 0.5 * (lo + hi)
        if (_hermite(x0, v0, x1, v1, h, th) - level) * outside < 0:
            lo = th
        else:
            hi = th
    return hi


@njit(cache=True)
def simulate_kernel(P, bh, b_max, edge_t, edge_s, n_edges, n_samples, sample_dt, dt_free,
                    dt_rest, out, impacts):
    """Integrate one event; fill ``out`` (n_samples x N_OUT) and ``impacts`` (t, v_in, v_out, stop).

    ``dt_free`` [s] is the step while the needle moves, ``dt_rest`` [s] while
    it rests at a stop (then only the smooth flux equation is integrated).
    Returns the number of impacts (may exceed MAX_IMPACTS; only the first are stored).
    """
    return integrate(P, bh, b_max, edge_t, edge_s, np.empty(0), n_edges, n_samples, sample_dt,
                     dt_free, dt_rest, out, impacts)


@njit(cache=True)
def integrate(P, bh, b_max, edge_t, edge_s, edge_u, n_edges, n_samples, sample_dt, dt_free,
              dt_rest, out, impacts):
    """``simulate_kernel`` with optional edge voltages: when ``edge_u`` is not empty, the
    voltage source P[P_U_SUPPLY] is set to ``edge_u[k]`` from edge k on (the voltage-driven
    mode, drive state RECORDED; P is changed in place)."""
    stroke = P[P_STROKE]
    D = derived_constants(P, bh, b_max)
    phi = 0.0
    x = 0.0
    v = 0.0
    mode = AT_SEAT
    play = 0.0
    t = 0.0
    k_edge = 0
    drive = edge_s[0]
    t_next_edge = edge_t[1] if n_edges > 1 else 1e30
    driven = edge_u.size > 0
    if driven:
        P[P_U_SUPPLY] = edge_u[0]
    n_imp = 0
    eps_t = 1e-13

    for j in range(n_samples):
        t_target = j * sample_dt
        while t < t_target - eps_t:
            h = min(dt_free if mode == FREE else dt_rest, t_target - t, t_next_edge - t,
                    TAU_FRACTION * electrical_time_constant(P, D, bh, b_max, drive, phi, x))
            # advance by h, handling impacts and releases inside the step
            remaining = h
            while remaining > eps_t:
                if mode == FREE:
                    phi1, x1, v1 = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, remaining)
                    if x1 < 0.0 or x1 > stroke:
                        level = 0.0 if x1 < 0.0 else stroke
                        th = _hermite_crossing(x, v, x1, v1, remaining, level)
                        h_hit = th * remaining
                        if h_hit <= 0.0 and x == level:
                            # Released by the static force, yet pushed straight back within
                            # the step (the flux decays): stay at the stop for this step, so
                            # time advances; the release is checked again at the next step.
                            mode = AT_POLE if level > 0.0 else AT_SEAT
                            phi, x, v = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, 0.0, remaining)
                            play = _update_play(P, play, phi)
                            x, v = level, 0.0
                            remaining = 0.0
                            continue
                        phi, x, v = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, h_hit)
                        play = _update_play(P, play, phi)
                        remaining -= h_hit
                        t_hit = t + (h - remaining)
                        at_pole = level > 0.0
                        v_out = -restitution(P, at_pole, v) * v
                        if n_imp < impacts.shape[0]:
                            impacts[n_imp, 0] = t_hit
                            impacts[n_imp, 1] = v
                            impacts[n_imp, 2] = v_out
                            impacts[n_imp, 3] = 1.0 if at_pole else -1.0
                        n_imp += 1
                        x = level
                        rest_mode = AT_POLE if at_pole else AT_SEAT
                        f = net_force(P, D, phi, x)
                        if abs(v_out) < P[P_V_STICK] and release_margin(P, rest_mode, f) <= 0.0:
                            mode = rest_mode
                            v = 0.0
                        else:
                            v = v_out
                    else:
                        phi, x, v = phi1, x1, v1
                        play = _update_play(P, play, phi)
                        remaining = 0.0
                else:
                    f0 = net_force(P, D, phi, x)
                    g0 = release_margin(P, mode, f0)
                    if g0 > 0.0:
                        mode = FREE
                        continue
                    phi1, x1, v1 = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, remaining)
                    f1 = net_force(P, D, phi1, x1)
                    g1 = release_margin(P, mode, f1)
                    if g1 > 0.0:
                        # Illinois regula falsi on the release margin (smooth in time);
                        # the release instant sets the whole closing trajectory
                        a, ga, b, gb = 0.0, g0, remaining, g1
                        side = 0
                        for _ in range(30):
                            hm = a + (b - a) * ga / (ga - gb)
                            pm, xm, vm = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, hm)
                            gm = release_margin(P, mode, net_force(P, D, pm, xm))
                            if gm > 0.0:
                                b, gb = hm, gm
                                if side == 1:
                                    ga *= 0.5
                                side = 1
                            else:
                                a, ga = hm, gm
                                if side == -1:
                                    gb *= 0.5
                                side = -1
                            if b - a < 1e-12:
                                break
                        h_rel = b
                        phi, x, v = _rk4(P, D, bh, b_max, drive, mode, play, phi, x, v, h_rel)
                        play = _update_play(P, play, phi)
                        remaining -= h_rel
                        mode = FREE
                    else:
                        phi, x, v = phi1, x1, v1
                        play = _update_play(P, play, phi)
                        remaining = 0.0
            t += h
            if t >= t_next_edge - eps_t:
                t = t_next_edge
                k_edge += 1
                drive = edge_s[k_edge]
                if driven:
                    P[P_U_SUPPLY] = edge_u[k_edge]
                t_next_edge = edge_t[k_edge + 1] if k_edge + 1 < n_edges else 1e30
        t = t_target
        _, _, _, i, u, _ = derivatives(P, D, bh, b_max, drive, mode, play, phi, x, v)
        out[j, OUT_U] = u
        out[j, OUT_I] = i
        out[j, OUT_PHI] = phi
        out[j, OUT_X] = x
        out[j, OUT_V] = v
        out[j, OUT_DRIVE] = drive
    return n_imp


@njit(cache=True, parallel=True)
def simulate_batch_kernel(P, bh, b_max, edge_t, edge_s, edge_u, n_edges, n_samples, sample_dt,
                          dt_free, dt_rest, out, impacts, n_impacts):
    """``integrate`` over many events (rows of every per-event array) on all cores
    (``edge_u`` with 0 columns: the modelled power stage)."""
    for e in prange(P.shape[0]):
        n_impacts[e] = integrate(P[e], bh, b_max, edge_t[e], edge_s[e], edge_u[e], n_edges[e],
                                 n_samples[e], sample_dt, dt_free, dt_rest, out[e], impacts[e])
