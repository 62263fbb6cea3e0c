"""The base fit of the paper's model: staged, from several starts, never silently on a bound.

Stages (after :mod:`.initial` has set the electrical and magnetic values from
the psi-i points at the two stops, i.e. with the recorded lift):

1. **mechanics**: only the mechanical parameters free, from the data's start
   and from the starts of :data:`MECHANICS_STARTS` (mass, spring and damping
   scaled: the bounce pattern has local minima in them); the best SSE wins;
2. **all**: every free parameter from the best mechanics fit, and (a control)
   straight from the start values; the lower SSE wins.

A parameter that ends on its box (:func:`on_bounds`) gets a box
:data:`WIDEN_FACTOR` times wider on that side and the stage "all" is run
again (at most :data:`MAX_WIDENINGS` times); one still on its bound after
that is reported as on the bound, without an interval
(:attr:`BaseFit.on_bound`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .fit import FitResult, Objective, Progress, fit
from .model import ModelSpace

#: Multipliers of the mechanics stage's further starts.
MECHANICS_STARTS: tuple[Mapping[str, float], ...] = (
    {"mechanics.mass_kg": 0.5, "mechanics.k_spring_N_per_m": 0.5},
    {"mechanics.mass_kg": 2.0, "mechanics.k_damping_Ns_per_m": 3.0},
    {"mechanics.k_spring_N_per_m": 3.0, "mechanics.k_damping_Ns_per_m": 0.3},
)
#: A box is widened by this factor (log parameters: on the ratio) on the side hit.
WIDEN_FACTOR = 10.0
MAX_WIDENINGS = 2
#: Distance to a bound (natural units) below which a parameter is on it.
BOUND_TOL = 1e-3


@dataclass
class BaseFit:
    """Result of :func:`fit_base`: the fit, the space it ended in (boxes widened), notes."""

    fit: FitResult
    space: ModelSpace
    on_bound: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def on_bounds(space: ModelSpace, f: FitResult) -> dict[str, str]:
    """Free parameters of ``f`` within :data:`BOUND_TOL` of a bound: name -> 'lower'/'upper'."""
    out = {}
    if not f.names:
        return out
    lo, hi = space.bounds(f.names)
    for j, name in enumerate(f.names):
        if f.x[j] - lo[j] < BOUND_TOL and space.specs[name].lo > 0:
            out[name] = "lower"
        elif hi[j] - f.x[j] < BOUND_TOL:
            out[name] = "upper"
    return out


def widen(space: ModelSpace, name: str, side: str, physical: Mapping[str, tuple] | None = None) -> bool:
    """Widen ``name``'s box on ``side``; False when it cannot grow (a physical limit)."""
    spec = space.specs[name]
    lo, hi = spec.lo, spec.hi
    limit_lo, limit_hi = (physical or {}).get(name, (0.0, math.inf))
    if spec.log:
        lo, hi = (lo / WIDEN_FACTOR, hi) if side == "lower" else (lo, hi * WIDEN_FACTOR)
    else:
        span = hi - lo
        lo, hi = (lo - span, hi) if side == "lower" else (lo, hi + span)
    lo, hi = max(lo, limit_lo), min(hi, limit_hi)
    if (lo, hi) == (spec.lo, spec.hi):
        return False
    space.specs[name] = dataclasses.replace(spec, lo=lo, hi=hi)
    return True


#: Limits no widening passes: the plant's own checks and the B-H table's extent.
PHYSICAL_LIMITS = {
    "mechanics.k_res_upper": (0.01, 0.98), "mechanics.k_res_lower": (0.01, 0.98),
    "mechanics.stroke_m": (1e-6, 0.0199), "magnetic.core.j_sat_T": (0.05, 2.4),
    "magnetic.casing.j_sat_T": (0.05, 2.4), "magnetic.plunger.j_sat_T": (0.05, 2.4),
    "magnetic.a_gap_m2": (1e-8, 9e-3), "magnetic.g_residual_m": (1e-8, 9e-3),
    "magnetic.core.mu_r": (1.5, 1e6),
}


def _scaled(space: ModelSpace, values: Mapping[str, float], factors: Mapping[str, float]) -> dict:
    out = dict(values)
    for name, f in factors.items():
        if name in space.specs:
            spec = space.specs[name]
            if out[name] > 0:
                out[name] = float(np.clip(out[name] * f, spec.lo, spec.hi))
    return out


def fit_base(train: Objective, names: Sequence[str], max_iter: int = 40,
             progress: Progress | None = None) -> BaseFit:
    """The staged, multi-start base fit of ``names`` (see the module docstring).

    ``train.space`` is copied (the boxes may be widened) and left pointing at the copy.
    """
    space = train.space.copy()
    train.space = space
    notes: list[str] = []
    names = tuple(names)
    mech = tuple(n for n in names if space.specs[n].group == "mechanical")
    start = dict(space.values)
    best: FitResult | None = None
    if mech and len(mech) < len(names):
        for factors in ({},) + MECHANICS_STARTS:
            st = _scaled(space, start, factors)
            what = "data" if not factors else ", ".join(f"{n.split('.')[-1]} x{f:g}"
                                                        for n, f in factors.items())
            got = fit(train, mech, start=st, max_iter=max_iter // 2, progress=progress,
                      label=f"fit: mechanics from the {what}")
            if best is None or got.sse < best.sse:
                best = got
        start = dict(best.values)
    result = fit(train, names, start=start, max_iter=max_iter, progress=progress,
                 label="fit: paper's model, all parameters")
    if best is not None:
        # also straight from the data's start values: the mechanics stage, with the
        # magnetics still at their start, can lead into a basin of its own
        direct = fit(train, names, start=dict(space.values), max_iter=max_iter,
                     progress=progress, label="fit: paper's model, all from the start values")
        if direct.sse < result.sse:
            result = direct
            notes.append("the base fit straight from the start values beat the staged one")
    hit = on_bounds(space, result)
    for _ in range(MAX_WIDENINGS):
        grown = [n for n, side in hit.items() if widen(space, n, side, PHYSICAL_LIMITS)]
        if not grown:
            break
        notes.append("on the bound, box widened and refitted: " + ", ".join(
            f"{n} ({hit[n]})" for n in grown))
        again = fit(train, names, start=result.values, max_iter=max_iter, progress=progress,
                    label="fit: paper's model, wider box")
        if again.sse > result.sse:
            break                  # the wider box found nothing better: still on the old bound
        result = again
        hit = on_bounds(space, result)
    for name in hit:
        result.ci95.pop(name, None)
        result.se_rel.pop(name, None)
    return BaseFit(result, space, hit, notes)
