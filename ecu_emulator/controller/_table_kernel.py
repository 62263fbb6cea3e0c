"""Compiled core of the base-value table; the typed API and the rules are ``lookup_table.py``.

Trilinear interpolation at one point, clamped to the grid, and the
normalised-LMS learning step, on the table's value array
``[iu, ip, iT, stop, field]``. The operations and their order are those of
the earlier pure-Python code (weights ``(wu * wp) * wt``, corners in the
order u, p, T with T fastest, zero weights skipped), so the numbers are
the same.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..plant._numpy_exact import first_above


@njit(cache=True)
def _axis(x, ax):
    """(lower node, upper node, lower weight, upper weight) of ``x`` on one
    axis, clamped; a one-point axis has one node of weight 1."""
    n = ax.size
    if n == 1:
        return 0, 0, 1.0, 0.0
    x = ax[0] if ax[0] > x else x                # Python's max(x, ax[0])
    x = ax[n - 1] if ax[n - 1] < x else x        # Python's min(x, ax[-1])
    i = first_above(ax, x) - 1                   # bisect.bisect_right - 1
    i = min(max(i, 0), n - 2)
    f = (x - ax[i]) / (ax[i + 1] - ax[i])
    return i, i + 1, 1.0 - f, f


@njit(cache=True)
def point_weights(ax_u, ax_p, ax_t, u, p, t, nodes, weights):
    """The corners (``nodes``: (8, 3) int) and trilinear weights (``weights``:
    8) of one point; returns how many (8, or fewer on one-point axes)."""
    iu0, iu1, wu0, wu1 = _axis(u, ax_u)
    ip0, ip1, wp0, wp1 = _axis(p, ax_p)
    it0, it1, wt0, wt1 = _axis(t, ax_t)
    nu = 1 if ax_u.size == 1 else 2
    npp = 1 if ax_p.size == 1 else 2
    nt = 1 if ax_t.size == 1 else 2
    m = 0
    for a in range(nu):
        iu, wu = (iu0, wu0) if a == 0 else (iu1, wu1)
        for b in range(npp):
            ip, wp = (ip0, wp0) if b == 0 else (ip1, wp1)
            for c in range(nt):
                it, wt = (it0, wt0) if c == 0 else (it1, wt1)
                nodes[m, 0], nodes[m, 1], nodes[m, 2] = iu, ip, it
                weights[m] = wu * wp * wt
                m += 1
    return m


@njit(cache=True)
def _interpolate(values, stop, nodes, weights, m):
    a, b = 0.0, 0.0
    for k in range(m):
        w = weights[k]
        if w != 0.0:
            a += w * values[nodes[k, 0], nodes[k, 1], nodes[k, 2], stop, 0]
            b += w * values[nodes[k, 0], nodes[k, 1], nodes[k, 2], stop, 1]
    return a, b


@njit(cache=True)
def lookup_point(values, ax_u, ax_p, ax_t, u, p, t, stop):
    """``[t_p, t_b]`` [s] of ``stop`` (0 opening, 1 closing) at (u, p, T)."""
    nodes = np.empty((8, 3), dtype=np.int64)
    weights = np.empty(8)
    m = point_weights(ax_u, ax_p, ax_t, u, p, t, nodes, weights)
    out = np.empty(2)
    out[0], out[1] = _interpolate(values, stop, nodes, weights, m)
    return out


@njit(cache=True)
def learn_point(values, original, ax_u, ax_p, ax_t, u, p, t, stop, y0, y1, eta,
                max_deviation):
    """One normalised-LMS step toward ``(y0, y1)`` at (u, p, T) in place
    (``max_deviation`` < 0: unbounded). Returns ``(learnt, new value)``;
    nothing changes when ``eta`` or the weights' norm is 0."""
    nodes = np.empty((8, 3), dtype=np.int64)
    weights = np.empty(8)
    m = point_weights(ax_u, ax_p, ax_t, u, p, t, nodes, weights)
    out = np.empty(2)
    a, b = _interpolate(values, stop, nodes, weights, m)
    e0, e1 = y0 - a, y1 - b
    norm = 0.0
    for k in range(m):
        norm += weights[k] * weights[k]
    if eta == 0.0 or norm == 0.0:
        out[0], out[1] = a, b
        return False, out
    for k in range(m):
        w = weights[k]
        if w == 0.0:
            continue
        iu, ip, it = nodes[k, 0], nodes[k, 1], nodes[k, 2]
        for f in range(2):
            e = e0 if f == 0 else e1
            new = values[iu, ip, it, stop, f] + eta * w * e / norm
            if max_deviation >= 0.0:
                o = original[iu, ip, it, stop, f]
                lo, hi = o - max_deviation, o + max_deviation
                new = np.minimum(np.maximum(new, lo), hi)         # np.clip
            values[iu, ip, it, stop, f] = np.maximum(new, 0.0)
    out[0], out[1] = _interpolate(values, stop, nodes, weights, m)
    return True, out
