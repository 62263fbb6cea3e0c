"""Compiled core of the converters; the channel model is specified in ``acquisition.py``.

``reading = clip(lo + rint((gain * x + offset + noise - lo) / lsb) * lsb,
lo, top)`` per sample, with the same operations in the same order as the
numpy expression it replaces (so the readings are the same numbers); the
noise is drawn by the caller from the channel's own generator.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..plant._numpy_exact import np_mean


@njit(cache=True)
def _reading(x, gain, offset, noise, lo, lsb, top):
    """One reading and whether it was clipped (NaN stays NaN, unclipped)."""
    y = gain * x + offset + noise
    y = lo + np.rint((y - lo) / lsb) * lsb
    if y < lo:
        return lo, True
    if y > top:
        return top, True
    return y, False


@njit(cache=True)
def quantise(x, gain, offset, noise, noise_at, lo, lsb, top, out):
    """Readings of ``x`` into ``out``; ``noise[noise_at + k]`` is sample k's
    noise (an empty ``noise``: ideal channel). Returns the clipped count."""
    n_over = 0
    noisy = noise.size > 0
    for k in range(x.size):
        y, over = _reading(x[k], gain, offset, noise[noise_at + k] if noisy else 0.0, lo, lsb,
                           top)
        out[k] = y
        n_over += over
    return n_over


@njit(cache=True)
def quantise_constant(value, n, gain, offset, noise, noise_at, lo, lsb, top, out):
    """:func:`quantise` of ``n`` samples of one true ``value`` into ``out[:n]``."""
    n_over = 0
    noisy = noise.size > 0
    for k in range(n):
        y, over = _reading(value, gain, offset, noise[noise_at + k] if noisy else 0.0, lo, lsb,
                           top)
        out[k] = y
        n_over += over
    return n_over


@njit(cache=True)
def mean_reading(value, n, gain, offset, noise, lo, lsb, top):
    """Mean (numpy's rounding) of ``n`` readings of one true ``value``:
    ``(mean, clipped count)``."""
    buf = np.empty(n)
    n_over = quantise_constant(value, n, gain, offset, noise, 0, lo, lsb, top, buf)
    return np_mean(buf, 0, n), n_over
