"""Error metrics and residual statistics: pure functions of arrays (SI units in, SI out).

- ``nrmse`` = ||y - y_hat|| / ||y - mean(y)||, ``fit_pct`` = 100 (1 - nrmse)
  (the "FIT" of system identification, as MATLAB's ``compare``).
- ``noise_sigma``: white-noise level of a sampled signal from its second
  differences (robust to edges and impacts through the median absolute
  deviation): for white noise of variance s^2, the second difference has
  variance 6 s^2; a smooth signal adds only y'' dt^2.
- ``ljung_box``: portmanteau whiteness test (Ljung & Box 1978).
- ``effective_n``: sample size corrected for autocorrelation (Bartlett).
- ``diebold_mariano``: is one model's squared error significantly lower than
  another's on the same held-out samples (Diebold & Mariano 1995), with the
  autocorrelation of the loss difference accounted for.
- ``crossing_time``, ``opening_time``, ``closing_time``: needle timing from a
  lift trace.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy import stats


def rms(x: np.ndarray) -> float:
    """Root mean square of the finite entries (NaN for none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """||y - y_hat|| / ||y - mean(y)|| over finite samples (dimensionless)."""
    y, y_hat = np.asarray(y, float), np.asarray(y_hat, float)
    ok = np.isfinite(y) & np.isfinite(y_hat)
    if not ok.any():
        return math.nan
    y, y_hat = y[ok], y_hat[ok]
    den = float(np.linalg.norm(y - y.mean()))
    return float(np.linalg.norm(y - y_hat)) / den if den > 0 else math.nan


def fit_pct(y: np.ndarray, y_hat: np.ndarray) -> float:
    """FIT [%] = 100 (1 - NRMSE)."""
    return 100.0 * (1.0 - nrmse(y, y_hat))


def noise_sigma(y: np.ndarray, t: np.ndarray | None = None) -> float:
    """Estimate the white-noise standard deviation of samples y (same unit as y).

    Uses only runs of equal time steps (within 1 %) when ``t`` is given, so a
    non-uniform grid does not inflate the second differences.
    """
    y = np.asarray(y, dtype=float)
    if t is not None:
        dt = np.diff(np.asarray(t, dtype=float))
        if dt.size < 2:
            return math.nan
        med = np.median(dt)
        even = np.abs(dt - med) <= 0.01 * med
        good = even[:-1] & even[1:]
    else:
        good = np.ones(max(y.size - 2, 0), dtype=bool)
    d2 = y[2:] - 2 * y[1:-1] + y[:-2]
    d2 = d2[good & np.isfinite(d2)]
    if d2.size < 5:
        return math.nan
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / math.sqrt(6.0)


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation rho_1..rho_max_lag of x (mean removed)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    max_lag = int(min(max_lag, n - 1))
    if n < 3 or max_lag < 1:
        return np.zeros(0)
    x = x - x.mean()
    c0 = float(x @ x)
    if c0 <= 0:
        return np.zeros(max_lag)
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(x, nfft)
    acov = np.fft.irfft(f * np.conj(f), nfft)[: max_lag + 1]
    return acov[1:] / c0


def ljung_box(x: np.ndarray, lags: int = 20) -> tuple[float, float]:
    """(Q statistic, p-value) of the Ljung-Box test; small p = not white."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    rho = autocorrelation(x, lags)
    if rho.size == 0:
        return math.nan, math.nan
    k = np.arange(1, rho.size + 1)
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - k)))
    return q, float(stats.chi2.sf(q, rho.size))


def effective_n(x: np.ndarray, max_lag: int = 200) -> float:
    """Effective number of independent samples n / (1 + 2 sum rho_k), summed while rho_k > 0.05."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    if n < 3:
        return float(n)
    rho = autocorrelation(x, max_lag)
    s = 0.0
    for r in rho:
        if r < 0.05:
            break
        s += r
    return float(n / (1.0 + 2.0 * s))


def effective_n_pooled(segments: Sequence[np.ndarray], max_lag: int = 200) -> float:
    """Sum of :func:`effective_n` over independent segments (one per event and channel)."""
    return float(sum(effective_n(s, max_lag) for s in segments if np.asarray(s).size))


def diebold_mariano(loss_a: Sequence[np.ndarray], loss_b: Sequence[np.ndarray]) -> tuple[float, float]:
    """Test whether loss b is lower than loss a on the same samples (per segment).

    ``loss_*`` are per-sample losses (e.g. squared normalised residuals) in
    independent segments (events). Returns (statistic, one-sided p-value for
    "b better than a"); the variance of the mean difference uses each
    segment's effective sample size.
    """
    d_all, var_terms = [], 0.0
    n_total = 0
    for a, b in zip(loss_a, loss_b, strict=False):
        d = np.asarray(a, float) - np.asarray(b, float)
        d = d[np.isfinite(d)]
        if d.size < 3:
            continue
        d_all.append(d)
        n_total += d.size
    if not d_all:
        return math.nan, math.nan
    mean = float(np.sum([d.sum() for d in d_all]) / n_total)
    for d in d_all:
        n_eff = effective_n(d)
        var_terms += d.size ** 2 * float(np.var(d)) / max(n_eff, 1.0)
    se = math.sqrt(var_terms) / n_total
    if se <= 0:
        return (math.inf if mean > 0 else 0.0), (0.0 if mean > 0 else 1.0)
    z = mean / se
    return z, float(stats.norm.sf(z))


def crossing_time(t: np.ndarray, y: np.ndarray, level: float, rising: bool,
                  t_from: float = -math.inf) -> float | None:
    """First time [s] at or after ``t_from`` where y crosses ``level`` (linear interpolation)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    sel = (t >= t_from) & np.isfinite(y)
    tt, yy = t[sel], y[sel]
    if tt.size == 0:
        return None
    hit = yy >= level if rising else yy <= level
    idx = np.nonzero(hit)[0]
    if idx.size == 0:
        return None
    j = int(idx[0])
    if j == 0:
        return float(tt[0])
    y0, y1 = yy[j - 1], yy[j]
    frac = (level - y0) / (y1 - y0) if y1 != y0 else 1.0
    return float(tt[j - 1] + frac * (tt[j] - tt[j - 1]))


def lift_plateau(lift: np.ndarray) -> float:
    """Upper-stop lift of a trace [m]: the 99th percentile of the finite samples."""
    lift = np.asarray(lift, float)
    lift = lift[np.isfinite(lift)]
    return float(np.percentile(lift, 99)) if lift.size else math.nan


def opening_time(t: np.ndarray, lift: np.ndarray, plateau: float, frac: float = 0.95) -> float | None:
    """First arrival at ``frac`` of the upper-stop lift after switch-on [s]."""
    return crossing_time(t, lift, frac * plateau, rising=True, t_from=0.0)


def closing_time(t: np.ndarray, lift: np.ndarray, plateau: float, t_off: float,
                 frac: float = 0.05) -> float | None:
    """First arrival below ``frac`` of the upper-stop lift after switch-off [s]."""
    return crossing_time(t, lift, frac * plateau, rising=False, t_from=t_off)
