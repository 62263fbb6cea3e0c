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

An estimate of the lift with a known error variance ``v`` per sample
(white ADC noise through the observer) squares its noise into the energy:
``E[(d + e)^2] = d^2 + v``, a floor as large as the optimum itself at the
seat. :func:`debiased_energy` removes it: the same window, the unclipped
estimate, ``(d / stroke)^2 - v / stroke^2`` integrated (an unbiased
estimate of W to first order), and never less than ``floor_fraction`` of
the removed term, so an event indistinguishable from rest still reads
positive (the search strategies take logarithms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _energy_kernel as _k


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


def _as_float_array(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def _check_record(t: np.ndarray, y: np.ndarray) -> None:
    if t.ndim != 1 or t.shape != y.shape or t.size == 0:
        raise ValueError(f"need two non-empty 1-D arrays of one length (got {t.shape}, {y.shape})")


def window_integral(t: np.ndarray, y: np.ndarray, a: float, b: float) -> float:
    """Trapezoidal integral of sampled y over [a, b] (``t`` increasing),
    interpolating at the ends."""
    t, y = _as_float_array(t), _as_float_array(y)
    _check_record(t, y)
    return float(_k.window_integral_kernel(t, y, float(a), float(b)))


def _to_pole(stop: str) -> bool:
    if stop == "pole":
        return True
    if stop == "seat":
        return False
    raise ValueError(f"stop must be 'pole' or 'seat' (got {stop!r})")


def window_start(t_s: np.ndarray, lift_m: np.ndarray, stroke_m: float, t_off_s: float,
                 stop: str, window: EnergyWindow) -> float:
    """Start [s] of the energy window: first arrival or deadline, whichever is first."""
    t_s, lift_m = _as_float_array(t_s), _as_float_array(lift_m)
    _check_record(t_s, lift_m)
    return float(_k.window_start_kernel(
        t_s, lift_m, float(stroke_m), float(t_off_s),
        _to_pole(stop), window.t_deadline_open_s, window.t_deadline_close_s,
        window.arrival_tolerance))


def bouncing_energy(t_s: np.ndarray, lift_m: np.ndarray, stroke_m: float, t_off_s: float,
                    stop: str, window: EnergyWindow = EnergyWindow()) -> float:
    """Bouncing energy W at ``stop`` ("pole" = opening, "seat" = closing), dimensionless.

    ``t_s`` [s, increasing] and ``lift_m`` [m] are the sampled (true or
    reconstructed) lift, clipped to [0, stroke] here; ``t_off_s`` is the
    switch-off edge. The window is :func:`window_start` plus
    ``t_window_s``; the opening window is cut at the switch-off edge, where
    the closing begins, and both at the end of the record; W is the
    :func:`window_integral` of ``(d / stroke)^2`` over it, divided by
    ``t_window_s``. Compiled (``_energy_kernel.py``).
    """
    t_s, lift_m = _as_float_array(t_s), _as_float_array(lift_m)
    _check_record(t_s, lift_m)
    return float(_k.bouncing_energy_kernel(
        t_s, lift_m, float(stroke_m), float(t_off_s),
        _to_pole(stop), window.t_window_s, window.t_deadline_open_s, window.t_deadline_close_s,
        window.arrival_tolerance))


#: An energy with its noise removed reads at least this fraction of the
#: noise term (see the module docstring).
DEBIASED_FLOOR_FRACTION = 0.1


def debiased_energy(t_s: np.ndarray, lift_m: np.ndarray, lift_raw_m: np.ndarray,
                    lift_var_m2: np.ndarray, stroke_m: float, t_off_s: float, stop: str,
                    window: EnergyWindow = EnergyWindow(),
                    floor_fraction: float = DEBIASED_FLOOR_FRACTION) -> float:
    """Bouncing energy of a noisy lift estimate with the noise's expected
    contribution removed (module docstring), dimensionless.

    :param lift_m: the estimate clipped to [0, stroke] [m] (the window start).
    :param lift_raw_m: the same estimate before the clip [m] (the integrand).
    :param lift_var_m2: its error variance per sample [m^2].
    :param floor_fraction: the result is at least this fraction of the removed term.
    """
    t_s, lift_m = _as_float_array(t_s), _as_float_array(lift_m)
    raw, var = _as_float_array(lift_raw_m), _as_float_array(lift_var_m2)
    _check_record(t_s, lift_m)
    _check_record(t_s, raw)
    _check_record(t_s, var)
    w, b = _k.debiased_energy_kernel(
        t_s, lift_m, raw, var, float(stroke_m), float(t_off_s), _to_pole(stop),
        window.t_window_s, window.t_deadline_open_s, window.t_deadline_close_s,
        window.arrival_tolerance)
    return float(max(w, floor_fraction * b))
