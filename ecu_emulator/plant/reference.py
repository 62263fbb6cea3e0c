"""Reference solution: the same model integrated by scipy's ``solve_ivp``.

Slow and independent of the fast integrator's step logic: an adaptive
high-order solver (DOP853) at tight tolerance, one solve per smooth piece,
with impacts and releases located by ``solve_ivp``'s event finder. Only the
model's right-hand side (``_kernel.derivatives``, the physics) is shared.
Used by the accuracy tests and ``scripts/bench_plant.py``; effects with
internal state (hysteresis) are not supported here.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.integrate import solve_ivp

from . import _kernel as k
from .drive import DrivePattern
from .effects import Effect
from .parameters import InjectorParameters, OperatingPoint
from .simulate import SAMPLE_RATE_HZ, Trace, _to_trace, bh_tables, pack_parameters

RTOL = 1e-10


def simulate_event_reference(params: InjectorParameters, op: OperatingPoint | None = None,
                             pattern: DrivePattern | None = None, effects: Iterable[Effect] = (),
                             sample_rate_hz: float = SAMPLE_RATE_HZ, rtol: float = RTOL) -> Trace:
    """Simulate one event with ``solve_ivp`` (DOP853, event location); same Trace as the fast path."""
    op = op or OperatingPoint()
    pattern = pattern or DrivePattern()
    effects = tuple(effects)
    if any(e.name == "hysteresis" and e.strength > 0 for e in effects):
        raise ValueError("the reference solver does not support the hysteresis effect")
    P = pack_parameters(params, op, effects)
    bh, b_max = bh_tables(params)
    # The plain-Python body, not the numba dispatcher: called from Python, an
    # overload of it compiled inside the fast kernels could be picked and fail to
    # box its array ("NRT_adapt_ndarray_to_python: descr is NULL", seen in one
    # test worker after others); a handful of divisions needs no JIT.
    D = k.derived_constants.py_func(P, bh, b_max)
    stroke = P[k.P_STROKE]
    edge_t, edge_s = pattern.edges(params.power_stage.sense_stage)
    t_end = pattern.t_end_s
    n = int(np.floor(t_end * sample_rate_hz + 1e-9)) + 1
    t_samples = np.arange(n) / sample_rate_hz
    out = np.zeros((n, k.N_OUT))
    impacts: list[tuple[float, float, float, float]] = []
    atol = np.array([1e-14, 1e-13, 1e-9])  # flux [Wb], lift [m], velocity [m/s]

    def rhs(drive, mode):
        def f(_t, y):
            d = k.derivatives(P, D, bh, b_max, drive, mode, 0.0, y[0], y[1], y[2])
            return [d[0], d[1], d[2]]
        return f

    def hit_seat(_t, y):
        return y[1]
    hit_seat.terminal, hit_seat.direction = True, -1  # type: ignore[attr-defined]  # read by solve_ivp

    def hit_pole(_t, y):
        return y[1] - stroke
    hit_pole.terminal, hit_pole.direction = True, 1  # type: ignore[attr-defined]  # read by solve_ivp

    def release(drive, mode):
        def g(_t, y):
            f = k.derivatives(P, D, bh, b_max, drive, mode, 0.0, y[0], y[1], 0.0)[5]
            return k.release_margin(P, mode, f)
        g.terminal, g.direction = True, 1
        return g

    y = np.array([0.0, 0.0, 0.0])
    mode: int = k.AT_SEAT
    bounds = list(edge_t) + [t_end]
    for seg in range(len(edge_t)):
        drive = int(edge_s[seg])
        t0, t1 = float(bounds[seg]), float(bounds[seg + 1])
        if t1 <= t0:
            continue
        t = t0
        while t < t1 - 1e-15:
            if mode == k.FREE:
                events = [hit_seat, hit_pole]
            else:
                f_now = k.derivatives(P, D, bh, b_max, drive, mode, 0.0, y[0], y[1], 0.0)[5]
                if k.release_margin(P, mode, f_now) > 0.0:
                    mode = k.FREE
                    continue
                events = [release(drive, mode)]
            sol = solve_ivp(rhs(drive, mode), (t, t1), y, method="DOP853", rtol=rtol, atol=atol,
                            events=events, dense_output=True)
            t_stop = float(sol.t[-1])
            idx = np.nonzero((t_samples >= t) & (t_samples <= t_stop))[0]
            if idx.size:
                ys = sol.sol(t_samples[idx])
                # samples are right-continuous at drive edges: the later piece overwrites
                for col, j in enumerate(idx):
                    phi, x, v = ys[:, col]
                    d = k.derivatives(P, D, bh, b_max, drive, mode, 0.0, phi, x, v)
                    out[j] = [d[4], d[3], phi, x, v, drive]
            y = sol.y[:, -1].copy()
            t = t_stop
            if sol.status == 1:                      # an event ended this piece
                if mode == k.FREE:
                    at_pole = sol.t_events[1].size > 0
                    level = stroke if at_pole else 0.0
                    v_in = y[2]
                    v_out = -k.restitution(P, at_pole, v_in) * v_in
                    impacts.append((t, v_in, v_out, 1.0 if at_pole else -1.0))
                    rest_mode = k.AT_POLE if at_pole else k.AT_SEAT
                    # a hair inside the stop, so the next piece cannot find its
                    # own start as an event (its first step may span a whole rebound)
                    y[1] = level - 1e-12 if at_pole else level + 1e-12
                    f = k.derivatives(P, D, bh, b_max, drive, rest_mode, 0.0, y[0], level, 0.0)[5]
                    if abs(v_out) < P[k.P_V_STICK] and k.release_margin(P, rest_mode, f) <= 0.0:
                        mode, y[2] = rest_mode, 0.0
                    else:
                        y[2] = v_out
                else:
                    mode = k.FREE
    imp = np.zeros((max(len(impacts), 1), 4))
    for n_imp, row in enumerate(impacts):
        imp[n_imp] = row
    return _to_trace(out, imp, len(impacts), n, 1.0 / sample_rate_hz, params, op, pattern,
                     effects, P[k.P_R_COIL])
