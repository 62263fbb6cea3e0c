"""The base fit of the paper's model: staged, from several starts, never silently on a bound.

Stages (after :mod:`.initial` has set the electrical and magnetic values from
the psi-i points at the two stops, i.e. with the recorded lift):

1. **mechanics**: only the mechanical parameters free, from the data's start
   and from the starts of :data:`MECHANICS_STARTS` (mass, spring and damping
   scaled: the bounce pattern has local minima in them); the best SSE wins;
2. **all, from several starts** (:func:`multi_start`): every free parameter,
   from the best mechanics fit, straight from the start values, from the
   starts a heuristic of :mod:`.initial` proposed but did not keep
   (:attr:`.model.ModelSpace.alternative_starts`), and from
   :data:`LHS_STARTS` points of a Latin hypercube around the start values in
   the log-scaled (natural-unit) box (a linear parameter, such as a
   restitution coefficient, over a share of its box: :func:`_half_width`);
   each start gets a short local fit
   (:data:`SHORT_ITER` evaluations), the :data:`POLISHED` best are fitted to
   the end, the lowest SSE wins. The bounce pattern has minima of its own:
   on a foreign injector of the benchmark one local fit from the data's
   start ended at SSE/n 73 (spring 2x, damping 2x, preload 0.7x the truth's),
   the same fit from the true mechanics at 1.2. (An SSE/n of 72 against 1.0
   on the same injector's events with and without a second rounding of the
   drive edges was a different matter: the rounding moved edges a sample,
   i.e. the data differed; see ``truth_injector.on_grid``);
3. **retry**: a base fit whose noise-normalised SSE per sample is above
   :data:`RETRY_SSE_PER_SAMPLE` (the noise alone gives ~1) is not handed on as
   if it fitted: :data:`RETRY_STARTS` further starts in a box twice as wide,
   around the best so far, the same way; still above
   :data:`FAR_SSE_PER_SAMPLE` after that, a note says so.

Every start's SSE is kept (:class:`StartRecord`, in the JSON's ``base_fit``).

A parameter that ends on its box (:func:`on_bounds`) gets a box
:data:`WIDEN_FACTOR` times wider on that side and the stage "all" is run
again (at most :data:`MAX_WIDENINGS` times); one still on its bound after
that is reported as on the bound, without an interval
(:attr:`BaseFit.on_bound`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.stats import qmc

from .fit import FitResult, Objective, Progress, fit
from .model import ModelSpace

#: Multipliers of the mechanics stage's further starts.
MECHANICS_STARTS: tuple[Mapping[str, float], ...] = (
    {"mechanics.mass_kg": 0.5, "mechanics.k_spring_N_per_m": 0.5},
    {"mechanics.mass_kg": 2.0, "mechanics.k_damping_Ns_per_m": 3.0},
    {"mechanics.k_spring_N_per_m": 3.0, "mechanics.k_damping_Ns_per_m": 0.3},
)
#: Latin-hypercube starts of the stage "all" (first try) and of the retry.
LHS_STARTS = 4
RETRY_STARTS = 6
#: Half-width of the hypercube around the start [natural units: 0.4 = x/÷1.5] by group;
#: the mechanics carry the bounce pattern's local minima, the electrical and magnetic
#: values are close to the data's already (:mod:`.initial`).
LHS_HALF_WIDTH = {"mechanical": 0.4, "electric": 0.05, "magnetic": 0.15}
LHS_HALF_WIDTH_OTHER = 0.15
#: A linear parameter's half-width: this share of its box's half-span.
LHS_BOX_SHARE = 0.35
#: Function evaluations of a start's short local fit; how many of them are polished.
SHORT_ITER = 8
POLISHED = 2
#: Noise-normalised SSE per sample above which the base fit is retried (noise alone: ~1).
#: Measured on the benchmark's foreign injectors, every fit retried (i10b2): #4 at 1.41 went
#: to 1.00, #6 at 1.16 and #1, #11, #19 at 2.31, 2.29, 2.41 stayed where they were (the
#: same minimum again: model error, not a missed minimum); a retry costs 4-7 s CPU.
RETRY_SSE_PER_SAMPLE = 1.3
#: Above this SSE per sample the base fit is far from the noise: a note says so.
FAR_SSE_PER_SAMPLE = 3.0
#: Seed of the hypercube (the starts are part of the method: the same data, the same starts).
LHS_SEED = 20_260_610

#: A box is widened by this factor (log parameters: on the ratio) on the side hit.
WIDEN_FACTOR = 10.0
MAX_WIDENINGS = 2
#: Distance to a bound (natural units) below which a parameter is on it.
BOUND_TOL = 1e-3


@dataclass
class StartRecord:
    """One start of the stage "all": where from, SSE per sample after its short fit and,
    if polished, after the full fit."""

    label: str
    short_sse_per_sample: float
    polished_sse_per_sample: float | None = None

    def to_dict(self) -> dict:
        return {"start": self.label, "short_sse_per_sample": self.short_sse_per_sample,
                "polished_sse_per_sample": self.polished_sse_per_sample}


@dataclass
class BaseFit:
    """Result of :func:`fit_base`: the fit, the space it ended in (boxes widened), notes."""

    fit: FitResult
    space: ModelSpace
    on_bound: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    starts: list[StartRecord] = field(default_factory=list)
    retried: bool = False
    wall_s: float = 0.0
    #: CPU time of the process (all threads) during the base fit
    cpu_s: float = 0.0

    @property
    def sse_per_sample(self) -> float:
        return self.fit.sse_per_sample

    @property
    def far_from_noise(self) -> bool:
        return self.sse_per_sample > FAR_SSE_PER_SAMPLE

    def starts_summary(self) -> dict:
        """What the JSON's ``base_fit`` says: the starts, the spread of their SSE."""
        short = [r.short_sse_per_sample for r in self.starts]
        return {"starts_tried": len(self.starts), "retried": self.retried,
                "sse_per_sample": self.sse_per_sample,
                "far_from_noise": self.far_from_noise,
                "far_threshold_sse_per_sample": FAR_SSE_PER_SAMPLE,
                "retry_threshold_sse_per_sample": RETRY_SSE_PER_SAMPLE,
                "short_sse_per_sample_min": min(short, default=math.nan),
                "short_sse_per_sample_median": float(np.median(short)) if short else math.nan,
                "short_sse_per_sample_max": max(short, default=math.nan),
                "wall_s": self.wall_s, "cpu_s": self.cpu_s,
                "starts": [r.to_dict() for r in self.starts]}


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
    t0, c0 = time.perf_counter(), time.process_time()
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
    starts = {"the mechanics stage": start} if best is not None else {}
    starts["the start values"] = dict(space.values)
    for what, alt in space.alternative_starts.items():
        # only the fitted parameters move: the held ones stay at the kept start's values
        starts[what] = dict(space.values) | {n: alt[n] for n in names if n in alt}
    starts.update(lhs_starts(space, names, space.values, LHS_STARTS, 1.0, "hypercube"))
    records: list[StartRecord] = []
    result = multi_start(train, names, starts, max_iter, records, progress)
    retried = False
    first = result.sse_per_sample
    if first > RETRY_SSE_PER_SAMPLE:
        retried = True
        more = lhs_starts(space, names, result.values, RETRY_STARTS, 2.0, "retry")
        again = multi_start(train, names, more, max_iter, records, progress)
        if again.sse < result.sse:
            result = again
        notes.append(f"base fit at SSE/n {first:.3g} (above the noise level, ~1) after "
                     f"{len(starts)} starts: retried from {len(more)} more, now SSE/n "
                     f"{result.sse_per_sample:.3g}")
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
    if result.sse_per_sample > FAR_SSE_PER_SAMPLE:
        notes.append(f"the base fit ends at SSE/n {result.sse_per_sample:.3g}, far "
                     f"above the noise level (~1), from {len(records)} starts: the paper's "
                     "model does not fit these data, or the fit did not find its minimum; "
                     "effects added to it may stand in for that")
    return BaseFit(result, space, hit, notes, records, retried,
                   round(time.perf_counter() - t0, 2), round(time.process_time() - c0, 2))


def _half_width(spec) -> float:
    """The hypercube's half-width of one parameter [natural units]: by group for a log
    parameter; a share :data:`LHS_BOX_SHARE` of its box for a linear one (a restitution
    coefficient's natural unit is 0.1 of its 0-1 range: the log rule would move it by
    +-0.04, and the bounce pattern's minima lie +-0.3 apart)."""
    if spec.log:
        return LHS_HALF_WIDTH.get(spec.group, LHS_HALF_WIDTH_OTHER)
    lo, hi = spec.z_bounds()
    return LHS_BOX_SHARE * 0.5 * (hi - lo)


def lhs_starts(space: ModelSpace, names: Sequence[str], centre: Mapping[str, float], n: int,
               scale: float, label: str) -> dict[str, dict[str, float]]:
    """``n`` starts of a Latin hypercube in natural units around ``centre``: half-width
    :func:`_half_width` x ``scale``, clipped into the box."""
    if n <= 0 or not names:
        return {}
    z0 = space.z_of(names, centre)
    lo, hi = space.bounds(names)
    hw = scale * np.array([_half_width(space.specs[m]) for m in names])
    u = qmc.LatinHypercube(d=len(names), seed=LHS_SEED + int(10 * scale)).random(n)
    out = {}
    for k, row in enumerate(u):
        z = np.clip(z0 + (2.0 * row - 1.0) * hw, lo, hi)
        out[f"{label} {k + 1}"] = space.values_from_z(names, z) | {
            m: v for m, v in centre.items() if m not in names}
    return out


def multi_start(train: Objective, names: Sequence[str], starts: Mapping[str, Mapping[str, float]],
                max_iter: int, records: list[StartRecord],
                progress: Progress | None = None, what: str = "paper's model") -> FitResult:
    """A short fit from each start, the :data:`POLISHED` best fitted to the end; the fit
    with the lowest SSE. Appends one :class:`StartRecord` per start to ``records``;
    ``what`` names the model in the progress labels."""
    short: list[tuple[FitResult, StartRecord]] = []
    for label, st in starts.items():
        got = fit(train, names, start=st, max_iter=SHORT_ITER, progress=progress,
                  label=f"fit: {what} from {label}")
        rec = StartRecord(label, got.sse_per_sample)
        records.append(rec)
        short.append((got, rec))
    short.sort(key=lambda pair: pair[0].sse)
    best: FitResult | None = None
    for got, rec in short[:POLISHED]:
        done = fit(train, names, start=got.values, max_iter=max_iter, progress=progress,
                   label=f"fit: {what}, polishing the start from {rec.label}")
        if done.sse > got.sse:
            done = got
        rec.polished_sse_per_sample = done.sse_per_sample
        if best is None or done.sse < best.sse:
            best = done
    assert best is not None
    return best
