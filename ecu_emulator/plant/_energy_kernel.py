"""Compiled core of the bouncing energy (Eqs. 15-16); the typed API is ``energy.py``.

One function, :func:`bouncing_energy_kernel`, does what ``energy.py``
specifies (window start at the first arrival or the deadline, trapezoidal
integral of the squared relative distance with interpolated ends) on an
increasing time axis, with numpy's rounding (``_numpy_exact``), so the
energies are the ones the earlier numpy implementation gave.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numpy_exact import first_above, first_at_or_above, interp, np_sum


@njit(cache=True)
def py_min(a, b):
    """Python's ``min(a, b)`` (also with a NaN: the first unless the second is smaller)."""
    return b if b < a else a


@njit(cache=True, error_model="numpy")
def _distance(x, stroke, to_pole):
    """Distance from the target stop of a clipped lift sample [m]."""
    return stroke - x if to_pole else x


@njit(cache=True, error_model="numpy")
def window_start_kernel(t, lift, stroke, t_off, to_pole, t_deadline_open, t_deadline_close,
                        arrival_tolerance):
    """energy.window_start (see there) on an increasing ``t``."""
    if to_pole:
        t0, deadline = 0.0, t_deadline_open
    else:
        t0, deadline = t_off, t_off + t_deadline_close
    level = arrival_tolerance * stroke
    k0 = first_at_or_above(t, t0)
    for j in range(k0, t.size):
        if _distance(lift[j], stroke, to_pole) <= level:
            if j == k0:
                t_arr = t[k0]
            else:
                d0 = _distance(lift[j - 1], stroke, to_pole)
                d1 = _distance(lift[j], stroke, to_pole)
                t_arr = t[j - 1] + (t[j] - t[j - 1]) * (d0 - level) / (d0 - d1)
            return py_min(t_arr, deadline)
    return deadline


@njit(cache=True, error_model="numpy")
def window_integral_kernel(t, y, a, b):
    """energy.window_integral (see there) on an increasing ``t``."""
    if b <= a:
        return 0.0
    i0 = first_above(t, a)
    i1 = first_at_or_above(t, b)
    m = max(i1 - i0, 0)
    tt = np.empty(m + 2)
    yy = np.empty(m + 2)
    tt[0], yy[0] = a, interp(a, t, y)
    for k in range(m):
        tt[k + 1] = t[i0 + k]
        yy[k + 1] = y[i0 + k]
    tt[m + 1], yy[m + 1] = b, interp(b, t, y)
    prod = np.empty(m + 1)
    for k in range(m + 1):
        prod[k] = (tt[k + 1] - tt[k]) * (yy[k + 1] + yy[k]) / 2.0    # np.trapezoid's terms
    return np_sum(prod, 0, m + 1)


@njit(cache=True, error_model="numpy")
def _window_bounds(t, lift, stroke, t_off, to_pole, t_window, t_deadline_open, t_deadline_close,
                   arrival_tolerance):
    """(start, end) of the energy window: from the arrival, ``t_window`` long,
    not past the switch-off at the pole nor past the record's end."""
    start = window_start_kernel(t, lift, stroke, t_off, to_pole, t_deadline_open,
                                t_deadline_close, arrival_tolerance)
    end = start + t_window
    if to_pole:
        end = py_min(end, t_off)
    return start, py_min(end, t[t.size - 1])


@njit(cache=True, error_model="numpy")
def bouncing_energy_kernel(t, lift_raw, stroke, t_off, to_pole, t_window, t_deadline_open,
                           t_deadline_close, arrival_tolerance):
    """W at the pole (``to_pole``) or the seat; ``t`` increasing [s], ``lift_raw`` [m]."""
    n = t.size
    lift = np.empty(n)
    y = np.empty(n)
    for k in range(n):
        v = lift_raw[k]
        v = 0.0 if v < 0.0 else (stroke if v > stroke else v)    # np.clip (NaN stays)
        lift[k] = v
        r = _distance(v, stroke, to_pole) / stroke
        y[k] = r * r
    start, end = _window_bounds(t, lift, stroke, t_off, to_pole, t_window, t_deadline_open,
                                t_deadline_close, arrival_tolerance)
    return window_integral_kernel(t, y, start, end) / t_window


@njit(cache=True, error_model="numpy")
def debiased_energy_kernel(t, lift, lift_raw, var, stroke, t_off, to_pole, t_window, t_deadline_open,
                           t_deadline_close, arrival_tolerance):
    """energy.debiased_energy: ``(W, B)``, the window integral of
    ``(d_raw / stroke)^2 - var / stroke^2`` and of ``var / stroke^2``, each
    over ``t_window``; the window from the clipped ``lift``."""
    n = t.size
    y = np.empty(n)
    b = np.empty(n)
    s2 = stroke * stroke
    for k in range(n):
        r = _distance(lift_raw[k], stroke, to_pole) / stroke
        b[k] = var[k] / s2
        y[k] = r * r - b[k]
    start, end = _window_bounds(t, lift, stroke, t_off, to_pole, t_window, t_deadline_open,
                                t_deadline_close, arrival_tolerance)
    return (window_integral_kernel(t, y, start, end) / t_window,
            window_integral_kernel(t, b, start, end) / t_window)
