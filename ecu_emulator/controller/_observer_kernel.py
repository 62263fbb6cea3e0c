"""Compiled core of the observers; the typed API and the specification are ``observer.py``.

Everything here works on plain float arrays of one sampled event (time axis
increasing and uniform, as the ADC delivers it) and the controller's
magnetic model as tables (``MagneticModel``). It computes exactly what the
module docstring of ``observer.py`` specifies, with numpy's rounding
(``plant/_numpy_exact.py``), so the reconstructions, energies and onsets
are those of the earlier numpy implementation.

Masks over an increasing time axis (``t >= a``, ``a <= t <= b``) are index
ranges here; an "edge interval" ``j`` is the sample interval
``t[j] < edge <= t[j + 1]`` that contains a commanded edge.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..plant._numpy_exact import first_above, first_at_or_above, interp_at, median, np_mean

#: Drift models (ObserverConfig.drift_model) as kernel codes.
DRIFT_CHARGE, DRIFT_TIME, DRIFT_TWO_TERM = 0, 1, 2


# --------------------------------------------------------------------------
# The magnetic model (MagneticModel's tables)
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def iron_mmf(phi, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end):
    """MagneticModel.iron_mmf_A for one flux [Wb]: np.interp in the uniform
    table (``theta_slopes`` its interval slopes, as np.interp computes them;
    ``grid_inv`` = points per Wb for the first guess of the interval), linear
    beyond it; odd."""
    mag = abs(phi)
    n = phi_grid.size
    if mag > phi_max:
        theta = theta_grid[n - 1] + (mag - phi_max) * slope_end
    elif mag != mag:
        return mag
    else:
        # The arithmetic guess, then the exact interval np.interp's search finds.
        j = int(mag * grid_inv)
        if j > n - 1:
            j = n - 1
        while j > 0 and phi_grid[j] > mag:
            j -= 1
        while j < n - 1 and phi_grid[j + 1] <= mag:
            j += 1
        if j == n - 1 or phi_grid[j] == mag:
            theta = theta_grid[j]
        else:
            theta = theta_slopes[j] * (mag - phi_grid[j]) + theta_grid[j]
    if phi > 0.0:
        return theta
    if phi < 0.0:
        return -theta
    return 0.0 * theta                # np.sign(0) * theta


@njit(cache=True, error_model="numpy")
def lift_from_flux(phi, i, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m,
                   g_residual, stroke):
    """MagneticModel.lift_m for one sample (unclipped; inf/NaN where phi = 0)."""
    gap = (n_turns * i - iron_mmf(phi, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end)) / \
        (phi * r_gap_per_m)
    return (g_residual + stroke) - gap


@njit(cache=True, error_model="numpy")
def flux_at_lift(i, lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m,
                 g_residual, stroke):
    """MagneticModel.flux_Wb for one current [A] at one (scalar) lift [m]:
    the MMF table at that gap, ``phi_grid * gap * R' + theta_grid``,
    inverted by interpolation (its entries computed where the bisection
    looks), linear beyond it."""
    gap = (g_residual + stroke) - lift
    c = gap * r_gap_per_m
    mmf = n_turns * abs(i)
    n = phi_grid.size
    last = phi_grid[n - 1] * c + theta_grid[n - 1]
    if mmf != mmf:
        return mmf
    if mmf > last:
        phi = phi_max + (mmf - last) / (c + slope_end)
    elif mmf < phi_grid[0] * c + theta_grid[0]:
        phi = phi_grid[0]
    else:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if phi_grid[mid] * c + theta_grid[mid] <= mmf:
                lo = mid
            else:
                hi = mid
        j = hi if phi_grid[hi] * c + theta_grid[hi] <= mmf else lo
        xj = phi_grid[j] * c + theta_grid[j]
        if j == n - 1 or xj == mmf:
            phi = phi_grid[j]
        else:
            xj1 = phi_grid[j + 1] * c + theta_grid[j + 1]
            slope = (phi_grid[j + 1] - phi_grid[j]) / (xj1 - xj)
            phi = slope * (mmf - xj) + phi_grid[j]
            if phi != phi:
                phi = slope * (mmf - xj1) + phi_grid[j + 1]
                if phi != phi and phi_grid[j] == phi_grid[j + 1]:
                    phi = phi_grid[j]
    return np.sign(i) * phi


# --------------------------------------------------------------------------
# Steady state before switch-off
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def steady_state_kernel(t, i, u_supply, u_coil, edges, t_inj, t_window, t_guard,
                        max_rel_change):
    """observer.find_steady_state: ``(found, t0, t1, i_mean, u_supply_mean,
    u_coil_mean, di)``; ``edges`` all commanded edges (the first, the
    switch-on, is not checked)."""
    t1 = t_inj - t_guard
    t0 = t1 - t_window
    if t0 <= 0.0:
        return False, t0, t1, 0.0, 0.0, 0.0, 0.0
    for k in range(1, edges.size):
        e = edges[k]
        if abs(e - t_inj) > 1e-12 and t0 - t_guard < e < t1 + t_guard:
            return False, t0, t1, 0.0, 0.0, 0.0, 0.0
    a = first_at_or_above(t, t0)
    b = first_above(t, t1)
    if b - a < 8:
        return False, t0, t1, 0.0, 0.0, 0.0, 0.0
    half = (b - a) // 2
    di = np_mean(i, a + half, b) - np_mean(i, a, a + half)
    i_mean = np_mean(i, a, b)
    if not i_mean > 0 or abs(di) > max_rel_change * i_mean:
        return False, t0, t1, 0.0, 0.0, 0.0, 0.0
    return True, t0, t1, i_mean, np_mean(u_supply, a, b), np_mean(u_coil, a, b), di


# --------------------------------------------------------------------------
# Quadrature and filters
# --------------------------------------------------------------------------

@njit(cache=True)
def edge_intervals(t, edges):
    """(interval j, edge index) per edge inside the record, in the edges' order."""
    out = np.empty((edges.size, 2), dtype=np.int64)
    m = 0
    n = t.size
    for k in range(edges.size):
        e = edges[k]
        if e <= t[0] or e > t[n - 1]:
            continue
        j = first_at_or_above(t, e) - 1
        if 0 <= j < n - 1:
            out[m, 0] = j
            out[m, 1] = k
            m += 1
    return out[:m]


@njit(cache=True, error_model="numpy")
def increments(t, y, edges, cuts):
    """observer._increments: integral of y over each sample interval
    (4-point rule inside a piece, 3-point rules at its ends, intervals with
    an edge split at it and each side extrapolated from its own piece)."""
    n = t.size
    dt = np.empty(n - 1)
    inc = np.empty(n - 1)
    for k in range(n - 1):
        dt[k] = t[k + 1] - t[k]
        inc[k] = 0.5 * (y[k] + y[k + 1]) * dt[k]
    n_cuts = cuts.shape[0]
    for p in range(n_cuts + 1):
        a = 0 if p == 0 else cuts[p - 1, 0] + 1
        b = n if p == n_cuts else cuts[p, 0] + 1
        m = b - a
        if m >= 4:
            for k in range(a + 1, b - 2):
                inc[k] = dt[k] / 24.0 * (-y[k - 1] + 13 * y[k] + 13 * y[k + 1] - y[k + 2])
        if m >= 3:
            inc[a] = dt[a] / 12.0 * (5 * y[a] + 8 * y[a + 1] - y[a + 2])
            k = b - 2
            inc[k] = dt[k] / 12.0 * (-y[k - 1] + 8 * y[k] + 5 * y[k + 1])
    for p in range(n_cuts):
        j = cuts[p, 0]
        te = edges[cuts[p, 1]]
        left = te - t[j]
        right = t[j + 1] - te
        y_l = y[j] + (y[j] - y[j - 1]) * left / dt[j - 1] if j >= 1 else y[j]
        y_r = y[j + 1] + (y[j + 1] - y[j + 2]) * right / dt[j + 1] if j + 2 < n else y[j + 1]
        inc[j] = 0.5 * (y[j] + y_l) * left + 0.5 * (y_r + y[j + 1]) * right
    return inc


@njit(cache=True)
def cumulative(inc):
    """``concatenate([[0], cumsum(inc)])``."""
    out = np.empty(inc.size + 1)
    out[0] = 0.0
    if inc.size:
        acc = inc[0]
        out[1] = acc
        for k in range(1, inc.size):
            acc = acc + inc[k]
            out[k + 1] = acc
    return out


@njit(cache=True, error_model="numpy")
def smooth(y, cuts):
    """observer._smooth: 5-tap binomial filter per piece between edges
    (pieces start at ``j + 1`` of each edge interval), two raw samples at
    each end of a piece."""
    n = y.size
    out = y.copy()
    starts = np.empty(cuts.shape[0] + 2, dtype=np.int64)
    m = 0
    starts[m] = 0
    m += 1
    for p in range(cuts.shape[0]):
        b = cuts[p, 0] + 1
        if 0 < b < n:
            dup = False
            for q in range(m):
                if starts[q] == b:
                    dup = True
            if not dup:
                starts[m] = b
                m += 1
    s = np.sort(starts[1:m])
    for q in range(m - 1):
        starts[q + 1] = s[q]
    starts[m] = n
    for q in range(m):
        a, b = starts[q], starts[q + 1]
        if b - a > 4:
            for k in range(a + 2, b - 2):
                out[k] = (y[k - 2] + 4 * y[k - 1] + 6 * y[k] + 4 * y[k + 1] + y[k + 2]) / 16.0
    return out


@njit(cache=True, error_model="numpy")
def fill_unobservable(t, x, ok):
    """observer._fill_unobservable: 0 before the first observable sample,
    linear between observable neighbours, last value held (in place)."""
    n = x.size
    first = -1
    for k in range(n):
        if ok[k]:
            first = k
            break
    if first < 0:
        x[:] = 0.0
        return
    n_ok = 0
    for k in range(n):
        if ok[k]:
            n_ok += 1
    if n_ok == n:
        return
    tp = np.empty(n_ok)
    xp = np.empty(n_ok)
    m = 0
    for k in range(n):
        if ok[k]:
            tp[m] = t[k]
            xp[m] = x[k]
            m += 1
    for k in range(first):
        x[k] = 0.0
    # The masked times increase: np.interp's interval found by walking
    # forward instead of a bisection per sample (the same interval).
    j = 0
    for k in range(first + 1, n):
        if not ok[k]:
            v = t[k]
            while j + 1 < n_ok and tp[j + 1] <= v:
                j += 1
            x[k] = interp_at(v, n_ok if v > tp[n_ok - 1] else j, tp, xp)


# --------------------------------------------------------------------------
# Position observer
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def _clip(v, hi):
    return 0.0 if v < 0.0 else (hi if v > hi else v)


@njit(cache=True, error_model="numpy")
def _open_at(phi_raw, q_scale, e_end, i_f, a, b, open_fraction, n_turns, phi_grid, theta_grid, theta_slopes,
             grid_inv, phi_max, slope_end, r_gap_per_m, g_residual, stroke):
    """Whether the preliminary estimate (``phi_raw - e_end q_scale``) puts
    the needle beyond ``open_fraction`` of the stroke over samples
    ``a .. b - 1`` (median; False for an empty range, as numpy's NaN median)."""
    x = np.empty(max(b - a, 0))
    for k in range(a, b):
        x[k - a] = _clip(lift_from_flux(phi_raw[k] - e_end * q_scale[k], i_f[k], n_turns, phi_grid, theta_grid,
                                        theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m, g_residual,
                                        stroke), stroke)
    return median(x, 0, x.size) > open_fraction * stroke


@njit(cache=True, error_model="numpy")
def reconstruct_anchors(t, u, i, edges, r_coil, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                        slope_end, r_gap_per_m, g_residual, stroke, i_min, t_end_avg,
                        drift_model, use_open_state, smoothing, rest_tolerance, open_fraction,
                        has_steady, ss_t0, ss_t1, ss_i):
    """First half of PositionObserver.reconstruct (see observer.py): the raw
    flux (Eq. 2 with the bridged edges), the charge and the drift anchors.
    ``edges``: the commanded edges > 0; ``has_steady``/``ss_*``: the open
    steady state (find_steady_state). Returns ``(phi_raw, q, i_f, cuts,
    n_anchors, anchors_t, anchors_w, anchors_e, two_term, system)``, the
    anchors including the one at switch-on; with ``two_term`` the 2x2
    system of the two error terms (``system`` = a00, a01, a10, a11), which
    the caller solves with ``np.linalg.solve`` (LAPACK's rounding, as before:
    the closed loop amplifies a last-bit difference to 1e-9 within 50 cycles)."""
    n = t.size
    cuts = edge_intervals(t, edges)
    y = np.empty(n)
    for k in range(n):
        y[k] = u[k] - r_coil * i[k]
    inc = increments(t, y, edges, cuts)
    for k in range(n - 1):
        inc[k] = inc[k] / n_turns                                         # Eq. 2
    q = cumulative(increments(t, i, edges, cuts))                          # charge [A s]
    i_f = smooth(i, cuts) if smoothing else i

    # End state: on the seat, flux = model flux at x = 0 for the measured current.
    k_end = first_at_or_above(t, t[n - 1] - t_end_avg)
    i_end = np_mean(i, k_end, n)
    phi_end_model = flux_at_lift(i_end, 0.0, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end,
                                 r_gap_per_m, g_residual, stroke)
    t_end = np_mean(t, k_end, n)
    q_end = np_mean(q, k_end, n)

    # Preliminary estimate (resistance error only), see observer.py.
    phi_raw = cumulative(inc)
    e_end = np_mean(phi_raw, k_end, n) - phi_end_model
    bridged = np.zeros(cuts.shape[0], dtype=np.bool_)
    q_scale = np.empty(n)
    by_charge = q_end > 0
    for k in range(n):
        q_scale[k] = q[k] / q_end if by_charge else t[k] / t_end
    a_ss, b_ss = 0, 0
    if has_steady:
        a_ss = first_at_or_above(t, ss_t0)
        b_ss = first_above(t, ss_t1)
    # The rest test's reference: the open steady state when the needle is
    # open there, else the end state (see observer.py).
    rest_corr = np.empty(n)
    for k in range(n):
        rest_corr[k] = e_end * q_scale[k]
    if has_steady and b_ss - a_ss > 1 and _open_at(phi_raw, q_scale, e_end, i_f, a_ss, b_ss, open_fraction,
                                                   n_turns, phi_grid, theta_grid, theta_slopes, grid_inv,
                                                   phi_max, slope_end, r_gap_per_m, g_residual, stroke):
        q_ss = np_mean(q, a_ss, b_ss)
        phi_open = flux_at_lift(ss_i, stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                                slope_end, r_gap_per_m, g_residual, stroke)
        e_ss = np_mean(phi_raw, a_ss, b_ss) - phi_open
        # The drift rate at the steady state (the true flux is constant
        # there): the least-squares slope of the raw flux over the window.
        t_mid = np_mean(t, a_ss, b_ss)
        sxy, sxx = 0.0, 0.0
        for k in range(a_ss, b_ss):
            sxy += (t[k] - t_mid) * phi_raw[k]
            sxx += (t[k] - t_mid) * (t[k] - t_mid)
        rate = sxy / sxx if sxx > 0 else 0.0
        for k in range(n):
            if k >= b_ss:
                rest_corr[k] = e_ss + rate * (t[k] - t_mid)
            elif q_ss > 0:
                rest_corr[k] = e_ss * q[k] / q_ss
    # x_pre is needed only before the edges and in the steady window: computed there.
    tol = rest_tolerance * stroke
    changed = False
    for p in range(cuts.shape[0]):
        j = cuts[p, 0]
        if j < 3 or j + 2 >= n:
            continue
        at_rest = True
        for k in range(j - 3, j + 1):
            x_pre = _clip(lift_from_flux(phi_raw[k] - rest_corr[k], i_f[k], n_turns,
                                         phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m,
                                         g_residual, stroke), stroke)
            if not stroke - x_pre <= tol:
                at_rest = False
        if at_rest and abs(i[j]) >= i_min:
            bridged[p] = True
            changed = True
    for p in range(cuts.shape[0]):
        if bridged[p]:
            # Raw currents: a filter would smear the fast fall.
            j = cuts[p, 0]
            f0 = flux_at_lift(i[j], stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end,
                              r_gap_per_m, g_residual, stroke)
            f1 = flux_at_lift(i[j + 1], stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                              slope_end, r_gap_per_m, g_residual, stroke)
            f2 = flux_at_lift(i[j + 2], stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                              slope_end, r_gap_per_m, g_residual, stroke)
            inc[j] = f1 - f0
            inc[j + 1] = f2 - f1
    if changed:
        phi_raw = cumulative(inc)
        e_end = np_mean(phi_raw, k_end, n) - phi_end_model

    # Anchors: 0 at switch-on, the open steady state if any, the end state.
    basis = t if drift_model == DRIFT_TIME else q
    anchors_t = np.zeros(3)
    anchors_w = np.zeros(3)
    anchors_e = np.zeros(3)
    n_a = 1
    if has_steady and use_open_state:
        if _open_at(phi_raw, q_scale, e_end, i_f, a_ss, b_ss, open_fraction, n_turns, phi_grid, theta_grid,
                    theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m, g_residual, stroke):
            phi_open = flux_at_lift(ss_i, stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                                    slope_end, r_gap_per_m, g_residual, stroke)
            anchors_t[n_a] = np_mean(t, a_ss, b_ss)
            anchors_w[n_a] = np_mean(basis, a_ss, b_ss)
            anchors_e[n_a] = np_mean(phi_raw, a_ss, b_ss) - phi_open
            n_a += 1
    anchors_t[n_a] = t_end
    anchors_w[n_a] = np_mean(basis, k_end, n)
    anchors_e[n_a] = e_end
    n_a += 1
    two_term = drift_model == DRIFT_TWO_TERM and n_a == 3
    system = np.zeros(4)
    if two_term:
        system[0] = np_mean(phi_raw, a_ss, b_ss)
        system[1] = np_mean(q, a_ss, b_ss)
        system[2] = np_mean(phi_raw, k_end, n)
        system[3] = np_mean(q, k_end, n)
    return phi_raw, q, i_f, cuts, n_a, anchors_t, anchors_w, anchors_e, two_term, system


@njit(cache=True, error_model="numpy")
def reconstruct_lift(t, phi_raw, q, i_f, cuts, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                     slope_end, r_gap_per_m, g_residual, stroke, i_min, drift_model, smoothing,
                     n_a, anchors_t, anchors_w, anchors_e, two_term, c0, c1):
    """Second half of PositionObserver.reconstruct: the drift correction
    (two-term with the coefficients ``c0``, ``c1``, else piecewise through
    the anchors), Eq. 7 per sample, the observable mask, the filled and
    clipped lift. Returns ``(phi, x, x_raw, observable)`` (``x_raw``: before
    the clip)."""
    n = t.size
    corr = np.zeros(n)
    if two_term:
        for k in range(n):
            corr[k] = c0 * phi_raw[k] + c1 * q[k]
    else:
        basis = t if drift_model == DRIFT_TIME else q
        _piecewise_correction(basis, t, anchors_t, anchors_w, anchors_e, n_a, corr)
    phi = np.empty(n)
    for k in range(n):
        phi[k] = phi_raw[k] - corr[k]
    phi_f = smooth(phi, cuts) if smoothing else phi
    x = np.empty(n)
    observable = np.empty(n, dtype=np.bool_)
    for k in range(n):
        x[k] = lift_from_flux(phi_f[k], i_f[k], n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                              slope_end, r_gap_per_m, g_residual, stroke)
        observable[k] = abs(i_f[k]) >= i_min and phi[k] > 0.0 and np.isfinite(x[k])
    fill_unobservable(t, x, observable)
    x_raw = x.copy()
    for k in range(n):
        x[k] = _clip(x[k], stroke)
    return phi, x, x_raw, observable


@njit(cache=True, error_model="numpy")
def _piecewise_correction(basis, t, anchors_t, anchors_w, anchors_e, n_a, corr):
    """observer._piecewise_correction into ``corr`` (zeros on entry)."""
    n = t.size
    for k in range(1, n_a):
        t0, t1 = anchors_t[k - 1], anchors_t[k]
        w0, w1 = anchors_w[k - 1], anchors_w[k]
        e0, e1 = anchors_e[k - 1], anchors_e[k]
        last = k == n_a - 1
        for m in range(n):
            if t[m] > t0 and (last or t[m] <= t1):
                if w1 - w0 > 0:
                    corr[m] = e0 + (e1 - e0) * (basis[m] - w0) / (w1 - w0)
                else:
                    corr[m] = e1


# --------------------------------------------------------------------------
# Motion onset
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def _rel(x, offset, rising):
    """The crossing variable: ``x - offset`` (rising) or ``offset - x``."""
    return x - offset if rising else offset - x


@njit(cache=True, error_model="numpy")
def _crossing(t, x, j0, j1, offset, rising):
    """motion_onset's crossing(): the last crossing of ``_rel`` from <= 0
    to > 0 at or before j1 (from j0), linear between samples: ``(found, t)``."""
    j = -1
    for k in range(j1, j0 - 1, -1):
        if _rel(x[k], offset, rising) <= 0.0:
            j = k
            break
    if j < 0 or j + 1 > j1:
        return False, 0.0
    y0, y1 = _rel(x[j], offset, rising), _rel(x[j + 1], offset, rising)
    frac = -y0 / (y1 - y0) if y1 != y0 else 0.0
    return True, t[j] + frac * (t[j + 1] - t[j])


@njit(cache=True, error_model="numpy")
def motion_onset_kernel(t, x, stroke, t_off, threshold):
    """observer.motion_onset: ``(has_lift_off, lift_off, has_release, release)``."""
    n = x.size
    level = threshold * stroke
    half = 0.5 * stroke
    k_off = first_at_or_above(t, t_off)
    has_lo, lift_off = False, 0.0
    for k in range(min(k_off, n)):
        if x[k] > half:
            has_lo, lift_off = _crossing(t, x, 0, k, level, True)
            break
    has_rel, release = False, 0.0
    if 0 < k_off < n and x[k_off - 1] > stroke - level:
        for k in range(k_off, n):
            if x[k] < half:
                found, r = _crossing(t, x, k_off - 1, k, stroke - level, False)
                if found:
                    has_rel, release = True, r - t_off
                break
    return has_lo, lift_off, has_rel, release


# --------------------------------------------------------------------------
# Array forms of the magnetic model (MagneticModel's public methods)
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def iron_mmf_array(phi, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end):
    """:func:`iron_mmf` per element of a flat array."""
    out = np.empty(phi.size)
    for k in range(phi.size):
        out[k] = iron_mmf(phi[k], phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end)
    return out


@njit(cache=True, error_model="numpy")
def lift_array(phi, i, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m,
               g_residual, stroke):
    """:func:`lift_from_flux` per element of two flat arrays of one size."""
    out = np.empty(phi.size)
    for k in range(phi.size):
        out[k] = lift_from_flux(phi[k], i[k], n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                                slope_end, r_gap_per_m, g_residual, stroke)
    return out


@njit(cache=True, error_model="numpy")
def flux_array_at_lift(i, lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end,
                       r_gap_per_m, g_residual, stroke):
    """:func:`flux_at_lift` per element of a flat array of currents, one lift."""
    out = np.empty(i.size)
    for k in range(i.size):
        out[k] = flux_at_lift(i[k], lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end,
                              r_gap_per_m, g_residual, stroke)
    return out


# --------------------------------------------------------------------------
# Variance of the reconstructed lift from the channels' white noise
# --------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def _rw_cov(k, a, b):
    """mean over j in [a, b) of min(k, j): the covariance of a unit random
    walk at sample k with its mean over the window [a, b)."""
    if k <= a:
        return float(k)
    if k >= b - 1:
        return (a + b - 1) / 2.0
    return ((k - a + 1) * (a + k) / 2.0 + (b - 1 - k) * k) / (b - a)


@njit(cache=True, error_model="numpy")
def _rw_var(a, b):
    """Variance of the mean over [a, b) of a unit random walk."""
    m = b - a
    return a + (m - 1) * (2.0 * m - 1.0) / (6.0 * m)


@njit(cache=True, error_model="numpy")
def _dflux_di(i0, lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end, r_gap_per_m,
              g_residual, stroke):
    """d(flux)/d(current) [Wb/A] at ``i0`` and a fixed ``lift`` (central difference, 1 mA)."""
    h_i = 1e-3
    return (flux_at_lift(i0 + h_i, lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                         slope_end, r_gap_per_m, g_residual, stroke)
            - flux_at_lift(i0 - h_i, lift, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                           slope_end, r_gap_per_m, g_residual, stroke)) / (2 * h_i)


@njit(cache=True, error_model="numpy")
def lift_variance(t, phi, phi_raw, q, i, observable, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv,
                  phi_max, slope_end, r_gap_per_m, g_residual, stroke, r_coil, var_u, var_i,
                  a_ss, b_ss, k_end, w_ss, w_end, k_from):
    """Variance [m^2] per sample of the reconstructed lift from white noise
    of the coil-voltage (``var_u`` [V^2]) and coil-current (``var_i``
    [A^2]) channels, to first order (observer.py, "Noise").

    The flux integral's error is a random walk of step variance
    ``(var_u + r_coil^2 var_i) (dt / N)^2`` minus the drift correction,
    which is linear in the anchors' errors: ``w_ss[k]`` and ``w_end[k]``
    are the correction's weights on the open steady state's error (window
    ``[a_ss, b_ss)``, ``b_ss = a_ss`` when there is none) and on the end
    state's (``[k_end, n)``); each anchor also carries the model-flux error
    of its mean current. The lift is ``x = g_res + stroke - (N i -
    Theta(phi)) / (R' phi)``: ``dx/di = -N / (R' phi)``, ``dx/dphi = (g +
    Theta'(phi) / R') / phi``. 0 where the sample is not observable and
    before sample ``k_from`` (not computed there)."""
    n = t.size
    dt = (t[n - 1] - t[0]) / (n - 1)
    sw2 = (var_u + r_coil * r_coil * var_i) * (dt / n_turns) ** 2
    has_ss = b_ss > a_ss
    v_end = _rw_var(k_end, n)
    i_end = np_mean(i, k_end, n)
    dphi_end = _dflux_di(i_end, 0.0, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                         slope_end, r_gap_per_m, g_residual, stroke)
    var_d_end = dphi_end * dphi_end * var_i / (n - k_end)
    v_ss, c_se, var_d_ss = 0.0, 0.0, 0.0
    if has_ss:
        v_ss = _rw_var(a_ss, b_ss)
        c_se = (a_ss + b_ss - 1) / 2.0
        i_ss = np_mean(i, a_ss, b_ss)
        dphi_ss = _dflux_di(i_ss, stroke, n_turns, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max,
                            slope_end, r_gap_per_m, g_residual, stroke)
        var_d_ss = dphi_ss * dphi_ss * var_i / (b_ss - a_ss)
    out = np.zeros(n)
    h_phi = 1e-10
    for k in range(k_from, n):
        if not observable[k]:
            continue
        al, be = w_ss[k], w_end[k]
        rw = k - 2.0 * be * _rw_cov(k, k_end, n) + be * be * v_end
        if has_ss:
            rw += -2.0 * al * _rw_cov(k, a_ss, b_ss) + al * al * v_ss + 2.0 * al * be * c_se
        var_phi = max(sw2 * rw + al * al * var_d_ss + be * be * var_d_end, 0.0)
        p = phi[k]
        theta = iron_mmf(p, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end)
        dtheta = (iron_mmf(p + h_phi, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end)
                  - iron_mmf(p - h_phi, phi_grid, theta_grid, theta_slopes, grid_inv, phi_max, slope_end)) / (2 * h_phi)
        gap = (n_turns * i[k] - theta) / (p * r_gap_per_m)
        dx_di = n_turns / (r_gap_per_m * p)
        dx_dphi = (gap + dtheta / r_gap_per_m) / p
        out[k] = dx_di * dx_di * var_i + dx_dphi * dx_dphi * var_phi
    return out


@njit(cache=True, error_model="numpy")
def correction_weights(t, phi_raw, q, drift_model, n_a, anchors_t, anchors_w, two_term, a00, a01, a10, a11):
    """The drift correction's weights per sample on the open steady state's
    error and on the end state's (reconstruct_lift's correction is linear
    in the anchors' errors): ``(w_ss, w_end)``. Two-term: ``[phi_raw, q]
    A^-1``; piecewise: the interpolation weights of the anchors (the one at
    switch-on has no error)."""
    n = t.size
    w_ss = np.zeros(n)
    w_end = np.zeros(n)
    if two_term:
        det = a00 * a11 - a01 * a10
        # A^-1 = [[a11, -a01], [-a10, a00]] / det; corr = [phi_raw, q] A^-1 [e_ss, e_end]
        for k in range(n):
            w_ss[k] = (phi_raw[k] * a11 - q[k] * a10) / det
            w_end[k] = (-phi_raw[k] * a01 + q[k] * a00) / det
        return w_ss, w_end
    basis = t if drift_model == DRIFT_TIME else q
    # anchors: 0 = switch-on (no error), 1 = the open state when n_a == 3, last = the end
    for seg in range(1, n_a):
        t0, t1 = anchors_t[seg - 1], anchors_t[seg]
        b0, b1 = anchors_w[seg - 1], anchors_w[seg]
        last = seg == n_a - 1
        for m in range(n):
            if t[m] > t0 and (last or t[m] <= t1):
                lam = (basis[m] - b0) / (b1 - b0) if b1 - b0 > 0 else 1.0
                if last:
                    w_end[m] += lam
                else:
                    w_ss[m] += lam
                if seg - 1 == 1:
                    w_ss[m] += 1.0 - lam
    return w_ss, w_end
