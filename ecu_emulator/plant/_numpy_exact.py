"""Compiled (numba) versions of numpy reductions with numpy's own rounding.

The controller's kernels (``controller/_observer_kernel.py``) and the energy
kernel (``_energy_kernel.py``) replace numpy calls on small arrays, whose
per-call overhead dominated ``Ecu.step``. They must give the same numbers
as the numpy code they replace (the regression test compares recorded runs),
so the reductions here follow numpy's algorithms, not just their maths:

* :func:`np_sum` is numpy's pairwise summation of a contiguous float64
  array (``pairwise_sum_DOUBLE``: a plain loop below 8 values, eight
  accumulators up to 128, halving above), which ``np.sum``, ``np.mean``
  and ``np.trapezoid`` use;
* :func:`interp` is ``np.interp`` for one point (the bracketing interval
  by bisection, the slope formula and the NaN fallbacks of numpy's C code);
* :func:`median` is ``np.median`` (middle value, or the mean of the two
  middle values).

``tests/test_observer_kernel.py`` checks them bit for bit against numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: numpy's PW_BLOCKSIZE (numpy/_core/src/umath/loops_utils.h.src).
_PW_BLOCK = 128


@njit(cache=True)
def _block_sum(a, lo, n):
    """numpy's pairwise leaf: a plain loop below 8 values, else eight
    accumulators (n <= 128)."""
    if n < 8:
        res = 0.0
        for k in range(lo, lo + n):
            res += a[k]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    k = 8
    stop = n - n % 8
    while k < stop:
        b = lo + k
        r0 += a[b]
        r1 += a[b + 1]
        r2 += a[b + 2]
        r3 += a[b + 3]
        r4 += a[b + 4]
        r5 += a[b + 5]
        r6 += a[b + 6]
        r7 += a[b + 7]
        k += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while k < n:
        res += a[lo + k]
        k += 1
    return res


@njit(cache=True)
def np_sum(a, lo, n):
    """``np.sum(a[lo:lo + n])`` with numpy's pairwise rounding (float64).

    Above a block numpy halves the range (rounded down to a multiple of 8)
    and adds the two halves' sums; here that recursion is an explicit
    post-order walk (numba's on-disk cache does not reload recursive
    functions)."""
    if n <= _PW_BLOCK:
        return _block_sum(a, lo, n)
    depth = 64
    los = np.empty(depth, dtype=np.int64)
    ns = np.empty(depth, dtype=np.int64)
    state = np.zeros(depth, dtype=np.int64)     # 0: new, 1: left done, 2: both done
    vals = np.empty(depth)
    top, nv = 0, 0
    los[0], ns[0] = lo, n
    while top >= 0:
        l, m = los[top], ns[top]
        if m <= _PW_BLOCK:
            vals[nv] = _block_sum(a, l, m)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if state[top] == 0:
            state[top] = 1
            top += 1
            los[top], ns[top], state[top] = l, n2, 0
        elif state[top] == 1:
            state[top] = 2
            top += 1
            los[top], ns[top], state[top] = l + n2, m - n2, 0
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@njit(cache=True)
def np_mean(a, lo, hi):
    """``np.mean(a[lo:hi])`` (NaN for an empty range, as numpy without the warning)."""
    n = hi - lo
    if n <= 0:
        return np.nan
    return np_sum(a, lo, n) / n


@njit(cache=True)
def bracket(x, xp):
    """numpy's interval of ``x`` in the increasing ``xp``: -1 below ``xp[0]``,
    ``len(xp)`` above ``xp[-1]``, else the largest ``j`` with ``xp[j] <= x``."""
    n = xp.size
    if x < xp[0]:
        return -1
    if x > xp[n - 1]:
        return n
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[hi] <= x:
        return hi
    return lo


@njit(cache=True)
def interp_at(x, j, xp, fp):
    """``np.interp(x, xp, fp)`` once the interval ``j = bracket(x, xp)`` is known."""
    n = xp.size
    if x != x:
        return x
    if j == -1:
        return fp[0]
    if j >= n:
        return fp[n - 1]
    if j == n - 1:
        return fp[j]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (x - xp[j]) + fp[j]
    if res != res:
        res = slope * (x - xp[j + 1]) + fp[j + 1]
        if res != res and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


@njit(cache=True)
def interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one point."""
    if xp.size == 1:            # numpy's special case: fp[0] for any x, NaN too
        return fp[0]
    if x != x:
        return x
    return interp_at(x, bracket(x, xp), xp, fp)


@njit(cache=True)
def median(a, lo, hi):
    """``np.median(a[lo:hi])`` (NaN if the range holds a NaN or is empty)."""
    n = hi - lo
    if n <= 0:
        return np.nan
    s = np.sort(a[lo:hi])
    if s[n - 1] != s[n - 1]:
        return np.nan
    m = n // 2
    if n % 2:
        return s[m]
    return (s[m - 1] + s[m]) / 2.0


@njit(cache=True)
def first_at_or_above(t, value):
    """``np.searchsorted(t, value, side="left")`` for an increasing ``t``."""
    lo, hi = 0, t.size
    while lo < hi:
        mid = (lo + hi) >> 1
        if t[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def first_above(t, value):
    """``np.searchsorted(t, value, side="right")`` for an increasing ``t``."""
    lo, hi = 0, t.size
    while lo < hi:
        mid = (lo + hi) >> 1
        if t[mid] <= value:
            lo = mid + 1
        else:
            hi = mid
    return lo
