"""Compiled summary of one true trace for the ECU's per-cycle report.

:func:`trace_summary_kernel` gives, in one call, what ``Ecu._report`` reads
of a plant trace: the Eq. 15 energy at both stops (``bouncing_energy_kernel``,
the same numbers), the speed before the first impact at each stop in its
phase (pole: from switch-on, seat: from switch-off; the first matching row of
the impact table, :func:`first_impact_row`, which ``Trace.first_impact`` uses
too) and the largest rebound after it (pole: until switch-off, seat: until the
end of the record). In small numpy calls the same cost some 30 us per
cylinder and cycle.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._energy_kernel import bouncing_energy_kernel
from ._numpy_exact import first_above, first_at_or_above


@njit(cache=True)
def first_impact_row(impact_table, at_pole, t_min):
    """Index of the first impact row at the pole (``at_pole``) or the seat
    at or after ``t_min`` [s]; -1 when there is none."""
    for r in range(impact_table.shape[0]):
        if (impact_table[r, 3] > 0) == at_pole and impact_table[r, 0] >= t_min:
            return r
    return -1


@njit(cache=True)
def _rebound(t, lift, stroke, t_off, t_impact, at_pole):
    """Largest excursion [m] away from the stop after an impact at ``t_impact``."""
    a = first_above(t, t_impact)
    if at_pole:
        b = first_at_or_above(t, t_off)
        if b <= a:
            return 0.0
        low = lift[a]
        for k in range(a + 1, b):
            if not lift[k] >= low:     # smaller, or NaN (which np.min passes on)
                low = lift[k]
                if low != low:
                    break
        return stroke - low        # = max(stroke - lift): the rounding is monotone
    if a >= t.size:
        return 0.0
    high = lift[a]
    for k in range(a + 1, t.size):
        if not lift[k] <= high:        # larger, or NaN (which np.max passes on)
            high = lift[k]
            if high != high:
                break
    return high


@njit(cache=True)
def trace_summary_kernel(t, lift, stroke, t_off, impact_table, t_window, t_deadline_open,
                         t_deadline_close, arrival_tolerance):
    """``(w_pole, w_seat, v_pole, v_seat, rebound_pole, rebound_seat)``:
    energies [-], first-impact speeds [m/s] (0 without an impact) and
    rebounds [m] (0 without an impact); see the module docstring."""
    out = np.zeros(6)
    out[0] = bouncing_energy_kernel(t, lift, stroke, t_off, True, t_window, t_deadline_open,
                                    t_deadline_close, arrival_tolerance)
    out[1] = bouncing_energy_kernel(t, lift, stroke, t_off, False, t_window, t_deadline_open,
                                    t_deadline_close, arrival_tolerance)
    for s in range(2):
        at_pole = s == 0
        r = first_impact_row(impact_table, at_pole, 0.0 if at_pole else t_off)
        if r >= 0:
            out[2 + s] = abs(impact_table[r, 1])
            out[4 + s] = _rebound(t, lift, stroke, t_off, impact_table[r, 0], at_pole)
    return out
