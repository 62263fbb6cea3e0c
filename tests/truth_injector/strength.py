"""Effect strength in noise levels, and the knob value for a wanted strength.

The strength of an effect on an injector is the RMS, over all samples of the
given events, of the change the effect makes to the current and to the lift,
each divided by its measurement noise (5 mA, 1 um): "10 noise levels in
current" means the effect moves the current by 50 mA RMS. The knob for a
wanted strength is found by bisection in log space (the effects grow
monotonically with their knobs; for ``elastic_pole_stop`` a *softer* stop is
stronger, so the search runs the other way).
"""

from __future__ import annotations

import math

import numpy as np

from .files import NOISE_I_A, NOISE_LIFT_M, simulate_events
from .model import TruthTrace
from .parameters import EFFECT_KNOBS, EventSpec, TruthInjector

#: Search interval of each knob (weak end first).
KNOB_RANGES: dict[str, tuple[float, float]] = {
    "eddy_current": (0.1, 3e4),
    "stop_adhesion": (0.01, 100.0),
    "lift_dependent_gas_force": (1e-4, 0.95),
    "hysteresis": (0.1, 3e4),
    "flux_leakage": (1e-3, 5.0),
    "elastic_pole_stop": (1e10, 1e4),
}


def _rms(diffs: list[np.ndarray]) -> float:
    d = np.concatenate(diffs)
    return float(np.sqrt(np.mean(d * d)))


def effect_size(inj: TruthInjector, specs: list[EventSpec], name: str, value: float,
                base: list[TruthTrace] | None = None, noise_i_A: float = NOISE_I_A,
                noise_lift_m: float = NOISE_LIFT_M) -> dict[str, float]:
    """``{"current": .., "lift": ..}``: RMS change in noise levels with effect ``name`` at ``value``.

    :param inj: the injector without the effect (its other effects stay).
    :param base: traces of ``inj`` for ``specs`` if already simulated.
    """
    base = base if base is not None else simulate_events(inj, specs)
    eff = simulate_events(inj.with_effect(name, value), specs)
    return {"current": _rms([e.i_A - b.i_A for e, b in zip(eff, base)]) / noise_i_A,
            "lift": _rms([e.x_m - b.x_m for e, b in zip(eff, base)]) / noise_lift_m}


def knob_for_noise_levels(inj: TruthInjector, specs: list[EventSpec], name: str, levels: float,
                          signal: str = "max", rel_tol: float = 0.05, max_iter: int = 30) -> float:
    """The knob value at which effect ``name`` is ``levels`` noise levels strong.

    :param signal: ``"current"``, ``"lift"`` or ``"max"`` (the larger of the two).
    :param rel_tol: stop when the strength is within this fraction of ``levels``.
    :raises ValueError: the wanted strength is outside what the knob range gives.
    """
    if name not in EFFECT_KNOBS:
        raise ValueError(f"unknown effect {name!r}")
    base = simulate_events(inj, specs)

    def strength(knob: float) -> float:
        size = effect_size(inj, specs, name, knob, base)
        return max(size.values()) if signal == "max" else size[signal]

    lo, hi = (math.log(v) for v in KNOB_RANGES[name])
    s_hi = strength(math.exp(hi))
    if s_hi < levels:
        raise ValueError(f"{name}: at most {s_hi:.3g} noise levels within its knob range, {levels} wanted")
    for _ in range(max_iter):
        mid = 0.5 * (lo + hi)
        s = strength(math.exp(mid))
        if abs(s - levels) <= rel_tol * levels:
            return math.exp(mid)
        lo, hi = (mid, hi) if s < levels else (lo, mid)
    return math.exp(0.5 * (lo + hi))
