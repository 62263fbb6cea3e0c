"""Bouncing energy (paper Eqs. 15-16) and its observation window.

The paper defines W = k_h * integral of h^2 over [0, t_EP], with h the
needle's deviation while it bounces. Taken literally with h = lift, "never
open" would be optimal; so here h is the *distance from the stop the needle
is meant to reach*, integrated over a window that cannot be dodged:

- opening (stop "pole"): d = stroke - x; closing (stop "seat"): d = x.
- The window opens at the needle's first arrival at the stop (within
  ``arrival_tolerance`` of the stroke) or at a deadline after the edge that
  starts the movement (switch-on for the opening, switch-off for the closing),
  whichever is first, and lasts ``t_window_s``.
- A needle that bounces pays for every rebound; one that arrives late pays
  for the distance still left at the deadline and after; one that never
  arrives pays for the full stroke over the whole window.
- W = (1 / t_window) * integral of (d / stroke)^2 dt: dimensionless, 0 for a
  needle that rests at its stop through the whole window, 1 for one that
  never leaves the other stop (k_h = 1 / (stroke^2 t_window)).

The same function serves Eq. 15 (true lift) and Eq. 16 (lift reconstructed
by the controller's observer), so both use the same window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EnergyWindow:
    """Window of the bouncing energy [s] (assumptions, chosen for the default injector:
    bounces die out within 1.5 ms; opening takes < 2 ms at 10 V, closing < 1.5 ms)."""

    t_window_s: float = 1.5e-3
    t_deadline_open_s: float = 2.5e-3     #: after switch-on
    t_deadline_close_s: float = 2.0e-3    #: after switch-off
    arrival_tolerance: float = 0.02       #: fraction of the stroke that counts as arrived

    def __post_init__(self) -> None:
        for name in ("t_window_s", "t_deadline_open_s", "t_deadline_close_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EnergyWindow.{name} must be > 0 s")
        if not 0 < self.arrival_tolerance < 0.5:
            raise ValueError("EnergyWindow.arrival_tolerance must be in (0, 0.5)")


def _first_crossing(t: np.ndarray, d: np.ndarray, level: float) -> float | None:
    """First time [s] the sampled distance d falls to ``level`` (linear between samples)."""
    below = np.nonzero(d <= level)[0]
    if below.size == 0:
        return None
    j = below[0]
    if j == 0:
        return float(t[0])
    d0, d1 = d[j - 1], d[j]
    return float(t[j - 1] + (t[j] - t[j - 1]) * (d0 - level) / (d0 - d1))


def window_integral(t: np.ndarray, y: np.ndarray, a: float, b: float) -> float:
    """Trapezoidal integral of sampled y over [a, b], interpolating at the ends."""
    if b <= a:
        return 0.0
    inner = (t > a) & (t < b)
    tt = np.concatenate([[a], t[inner], [b]])
    yy = np.concatenate([[np.interp(a, t, y)], y[inner], [np.interp(b, t, y)]])
    return float(np.trapezoid(yy, tt))


def window_start(t_s: np.ndarray, lift_m: np.ndarray, stroke_m: float, t_off_s: float,
                 stop: str, window: EnergyWindow) -> float:
    """Start [s] of the energy window: first arrival or deadline, whichever is first."""
    if stop == "pole":
        t0, deadline, d = 0.0, window.t_deadline_open_s, stroke_m - lift_m
    elif stop == "seat":
        t0, deadline, d = t_off_s, t_off_s + window.t_deadline_close_s, lift_m
    else:
        raise ValueError(f"stop must be 'pole' or 'seat' (got {stop!r})")
    sel = t_s >= t0
    t_arr = _first_crossing(t_s[sel], d[sel], window.arrival_tolerance * stroke_m)
    return deadline if t_arr is None else min(t_arr, deadline)


def bouncing_energy(t_s: np.ndarray, lift_m: np.ndarray, stroke_m: float, t_off_s: float,
                    stop: str, window: EnergyWindow = EnergyWindow()) -> float:
    """Bouncing energy W at ``stop`` ("pole" = opening, "seat" = closing), dimensionless.

    ``t_s`` [s] and ``lift_m`` [m] are the sampled (true or reconstructed)
    lift; ``t_off_s`` is the switch-off edge. The opening window is cut at the
    switch-off edge, where the closing begins.
    """
    t_s = np.asarray(t_s, dtype=float)
    lift_m = np.clip(np.asarray(lift_m, dtype=float), 0.0, stroke_m)
    start = window_start(t_s, lift_m, stroke_m, t_off_s, stop, window)
    end = start + window.t_window_s
    d = (stroke_m - lift_m) if stop == "pole" else lift_m
    if stop == "pole":
        end = min(end, t_off_s)
    end = min(end, float(t_s[-1]))
    return window_integral(t_s, (d / stroke_m) ** 2, start, end) / window.t_window_s
