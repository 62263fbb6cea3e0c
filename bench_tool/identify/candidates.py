"""Test candidate effects: extend the model by one effect, fit, judge on held-out data.

Each candidate is an effect of the plant's library with one strength
parameter. Testing it:

1. a coarse scan of the strength (baseline parameters as fitted) gives a
   start value and the effect's sensitivity column (for the score test and
   for choosing the key parameters);
2. least squares on the strength plus the baseline parameters (all of them
   by default: the baseline fit has absorbed the effect into several of
   them, and a refit of only the most collinear few was measured to stall
   far from the truth), starting from the baseline fit; with ``n_key`` set,
   only the ``n_key`` baseline parameters whose sensitivity is most
   collinear with the effect's;
3. the held-out residual is compared with the current model's: relative
   gain in normalised SSE, a test of that gain against the measurement noise
   (:func:`noise_test`), a Diebold-Mariano test of the per-sample squared
   errors (reported), and the change of BIC / AIC on the training data.

:func:`verdict` is the rule (used by :func:`accept`, :func:`rejudge` and
:func:`compare`): gain >= ``min_gain``, noise-test p-value < ``alpha``, BIC
lower, and, judged at the effect's best fit (:func:`compare` after the
multi-start refit), the effect removes at least ``min_misfit_share`` of the
held-out misfit above the noise (:func:`misfit_share`). An effect that fails
any of them is not added; one that fails only the last is a *partial*
candidate: it explains part of the misfit, the rest is something else.

An effect with shape settings (:data:`SHAPES`: the hysteron's width) is
tested once per setting; the setting whose candidate fit has the lowest
training SSE stands for the effect (:func:`.pipeline.test_candidates`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from scipy import stats

from ecu_emulator.plant import EFFECTS

from .fit import FitResult, Objective, Progress, Residual, fit, information_criteria
from .metrics import diebold_mariano, effective_n_pooled

SCAN = (0.1, 0.3, 0.6, 1.0, 2.0)   #: start strengths, multiples of the typical range's top
#: Shape settings a candidate is tested with (effect -> variants; the one whose candidate
#: fit has the lowest *training* SSE is judged on held-out data like any other): the
#: hysteron's half-width in flux, x0.5 to x4 of the plant's default (2 uWb, a few % of
#: the default injector's working flux). A loop's width is a property of the steel in B;
#: in flux it grows with the iron section and with the turns the fitted model divides the
#: flux linkage by. Measured on a foreign injector (benchmark, hysteresis case 0; its play
#: is 3.5 uWb on 475 turns, fitted with 340): 1 / 2 / 4 / 8 uWb gave training SSE/n 2.22 /
#: 1.68 / 1.19 / 1.47 and a cut where it showed of 1.6x / 2.2x / 12x / 2.1x.
SHAPES: dict[str, tuple[dict[str, float], ...]] = {
    "hysteresis": tuple({"width_Wb": w} for w in (1e-6, 2e-6, 4e-6, 8e-6)),
}

#: An effect is added only when, at its best fit (:func:`compare` after the multi-start
#: refit), it removes at least this share of the held-out misfit above the noise
#: (:func:`misfit_share`, pooled over current and lift). Measured on the foreign benchmark
#: (scripts/bench_identify.py --foreign, its 15 library-effect cases of --effect-cases 3 and
#: effect-free #1, #5, #11, #16, #19, with this rule off): the 14 library effects named
#: first removed 32-106 % at their best fit (lift_dependent_gas_force #0, base fit SSE/n 73,
#: 32 %; the next lowest hysteresis #2, 68 %); effect-free #1's impact_law (the paper's model's
#: own error on that injector) 25 %, and stop_adhesion #1's second-round
#: lift_dependent_gas_force 11 %. The share of a screening fit is not judged: there the real
#: effect of lift_dependent_gas_force #2 removed 19 % (100 % after the refit). Pooled, not
#: per channel: a channel with little excess gives large shares to wrong candidates
#: (hysteresis #2's coil_resistance: lift 49-80 %, pooled 10-16 %).
MIN_MISFIT_SHARE = 0.3


@dataclass
class CandidateResult:
    """One candidate tested on top of a model."""

    name: str
    round: int
    strength: float
    ci95: tuple[float, float]
    unit: str
    key_params: tuple[str, ...]
    score: float                    #: linearised share of training SSE (score test)
    train_sse: float
    val_sse: float
    val_gain: float                 #: 1 - val_sse / val_sse of the model it extends
    noise_z: float
    noise_p: float
    dm_stat: float
    dm_p: float
    delta_bic: float
    delta_aic: float
    accepted: bool = False
    reason: str = ""
    #: share of the held-out misfit above the noise it removes (:func:`misfit_share`)
    misfit_share: float = math.nan
    misfit_share_current: float = math.nan
    misfit_share_lift: float | None = None
    #: passed every test but :data:`MIN_MISFIT_SHARE`: explains only part of the misfit
    partial: bool = False
    #: the effect's shape settings this test used (:data:`SHAPES`; empty: the plant's)
    shape: dict[str, float] = field(default_factory=dict)
    fit: FitResult | None = field(default=None, repr=False)
    val_residual: Residual | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("fit", "val_residual")}


@dataclass(frozen=True)
class CandidateOptions:
    n_key: int | None = None
    max_iter: int = 15
    min_gain: float = 0.05
    alpha: float = 0.01
    min_misfit_share: float = MIN_MISFIT_SHARE


def losses(res: Residual) -> list[np.ndarray]:
    """Per-sample squared normalised residuals, one array per event and channel."""
    return [s * s for s in res.current + res.lift if s.size]


def excess(res: Residual) -> tuple[float, float | None]:
    """Held-out SSE above the noise's expectation, (current, lift or None without lift).

    The residual is normalised by the noise level, so white noise alone has an
    expected SSE of one per sample.
    """
    cur = sum(float(c @ c) - c.size for c in res.current)
    lifts = [x for x in res.lift if x.size]
    lift = sum(float(x @ x) - x.size for x in lifts) if lifts else None
    return cur, lift


def _share(before: float, after: float) -> float:
    return (before - after) / before if before > 0 else math.nan


@dataclass(frozen=True)
class MisfitShare:
    """How much of a model's held-out misfit above the noise another model removes."""

    total: float                 #: pooled over the channels (the rule's number)
    current: float
    lift: float | None


def misfit_share(before: Residual, after: Residual) -> MisfitShare:
    """Share of ``before``'s held-out excess (:func:`excess`) that ``after`` removes (nan
    where ``before`` has none): 1 - excess_after / excess_before, pooled and per channel."""
    (c0, x0), (c1, x1) = excess(before), excess(after)
    total = _share(c0 + (x0 or 0.0), c1 + (x1 or 0.0))
    lift = _share(x0, x1) if x0 is not None and x1 is not None else None
    return MisfitShare(total, _share(c0, c1), lift)


def noise_test(res_a: Residual, res_b: Residual) -> tuple[float, float]:
    """Is model b's held-out SSE lower than model a's by more than the noise explains?

    With y = f + n (n white, unit variance in normalised units) and both
    residuals on the same samples, SSE_a - SSE_b = sum (r_a - r_b)(r_a + r_b)
    has, given f, the noise part -2 sum (r_a - r_b) n: standard deviation
    2 sqrt(sum (r_a - r_b)^2). It is inflated by b's residual variance (when
    above 1) and by n / n_eff of b's residual (coloured noise). Returns
    (z, one-sided p-value).
    """
    ra, rb = res_a.vector(), res_b.vector()
    if ra.size == 0 or ra.size != rb.size:
        return math.nan, math.nan
    d_sse = float(ra @ ra - rb @ rb)
    diff = ra - rb
    dd = float(diff @ diff)
    if dd <= 0:
        return 0.0, 0.5
    s2b = max(1.0, float(rb @ rb) / rb.size)
    n_eff = effective_n_pooled(res_b.segments())
    kappa = rb.size / max(n_eff, 1.0)
    z = d_sse / (2.0 * math.sqrt(dd * s2b * kappa))
    return z, float(stats.norm.sf(z))


def scan_strength(obj: Objective, values: Mapping[str, float], name: str) -> tuple[float, float, np.ndarray, float]:
    """(best start strength, its SSE, sensitivity column d r / d z at the smallest step, z step)."""
    space = obj.space
    key = f"effect.{name}"
    spec = space.specs[key]
    typical_hi = EFFECTS[name].typical[1]
    strengths = [min(f * typical_hi, spec.hi) for f in SCAN]
    sets = [dict(values) | {key: 0.0}] + [dict(values) | {key: s} for s in strengths]
    res = obj.residuals(sets)
    sse = [r.sse for r in res]
    best = int(np.argmin(sse))
    z1 = spec.to_z(strengths[0]) - spec.to_z(0.0)
    col = (res[1].vector() - res[0].vector()) / z1
    # no scanned strength beats "off": start just above 0 (next to the current model)
    start = strengths[best - 1] if best > 0 else 0.1 * strengths[0]
    return start, sse[best], col, z1


def key_parameters(J_base: np.ndarray, names: Sequence[str], col: np.ndarray, n_key: int) -> list[str]:
    """The baseline parameters whose sensitivity is most collinear with ``col``."""
    if not len(names) or n_key <= 0:
        return []
    norms = np.linalg.norm(J_base, axis=0) * (np.linalg.norm(col) or 1.0)
    cos = np.abs(J_base.T @ col) / np.where(norms > 0, norms, np.inf)
    order = np.argsort(-cos)
    return [names[j] for j in order[:n_key] if cos[j] > 0]


def test_candidate(name: str, round_no: int, train: Objective, val: Objective,
                   current: FitResult, current_val: Residual, score: float,
                   col: np.ndarray, start_strength: float, opts: CandidateOptions,
                   progress: Progress | None = None,
                   prior_start: Mapping[str, float] | None = None) -> CandidateResult:
    """Fit candidate ``name`` on top of the model ``current`` (whose space already holds the effect).

    Two starts: the current fit with the scanned strength, and (when given)
    ``prior_start`` with the effect at the middle of its typical range; the
    baseline may have absorbed the effect so completely (e.g. leakage into
    turns and gap area) that the path from its solution ends next to 0.
    The better training fit counts.
    """
    space = train.space
    key = f"effect.{name}"
    if opts.n_key is None:
        keys = list(current.names)
    else:
        keys = key_parameters(current.jac, current.names, col, opts.n_key)
    starts = [dict(current.values) | {key: start_strength}]
    if prior_start is not None:
        lo, hi = EFFECTS[name].typical
        starts.append(dict(current.values) | dict(prior_start) | {key: 0.5 * (lo + hi)})
    res = None
    for k, start in enumerate(starts):
        r = fit(train, [key] + keys, start=start, max_iter=opts.max_iter, progress=progress,
                label=f"  candidate {name}" + (" (from the prior)" if k else ""))
        if res is None or r.sse < res.sse:
            res = r
    val_res = val.at(res.values)
    val_sse = val_res.sse
    gain = 1.0 - val_sse / current_val.sse if current_val.sse > 0 else 0.0
    dm, p = diebold_mariano(losses(current_val), losses(val_res))
    nz, np_ = noise_test(current_val, val_res)
    share = misfit_share(current_val, val_res)
    n = res.n_obs
    n_eff = res.n_eff
    _, bic_c = information_criteria(res.sse, n, n_eff, 1)
    _, bic_0 = information_criteria(current.sse, n, n_eff, 0)
    aic_c, _ = information_criteria(res.sse, n, n_eff, 1)
    aic_0, _ = information_criteria(current.sse, n, n_eff, 0)
    return CandidateResult(
        name=name, round=round_no, strength=res.values[key], ci95=res.ci95[key],
        unit=space.specs[key].unit, key_params=tuple(keys), score=score, train_sse=res.sse,
        val_sse=val_sse, val_gain=gain, noise_z=nz, noise_p=np_, dm_stat=dm, dm_p=p, delta_bic=bic_c - bic_0,
        delta_aic=aic_c - aic_0, misfit_share=share.total, misfit_share_current=share.current,
        misfit_share_lift=share.lift, fit=res, val_residual=val_res)


class Verdict(NamedTuple):
    """The rule's answer: added or not, why (in words), and whether the candidate is partial
    (it passed every test but explains too small a share of the misfit)."""

    ok: bool
    reason: str
    partial: bool = False


def verdict(gain: float, p: float, delta_bic: float, share: MisfitShare,
            opts: CandidateOptions, at_best_fit: bool) -> Verdict:
    """The rule for adding an effect (module docstring); one implementation for
    :func:`accept`, :func:`rejudge` and :func:`compare`.

    ``at_best_fit``: the effect's share is judged only on its best fit (all parameters
    refitted from several starts); a screening fit's share is reported, not judged: it can
    be far below what the effect explains (:data:`MIN_MISFIT_SHARE`).
    """
    if not math.isfinite(gain) or gain < opts.min_gain:
        return Verdict(False, f"held-out SSE {'+' if gain < 0 else '-'}{abs(100 * gain):.1f} %: "
                              f"below the {100 * opts.min_gain:.0f} % needed")
    if not p < opts.alpha:
        return Verdict(False, f"held-out gain not significant against the noise (p = {p:.2g})")
    if not delta_bic < 0:
        return Verdict(False, f"BIC does not fall (dBIC = {delta_bic:+.1f})")
    total = f"{_pct(share.total)} of the held-out misfit above the noise"
    channels = f"current {_pct(share.current)}" + (
        f", lift {_pct(share.lift)}" if share.lift is not None else "")
    if at_best_fit and not share.total >= opts.min_misfit_share:
        if not math.isfinite(share.total):
            return Verdict(False, "the held-out residual is not above the noise: nothing to explain")
        return Verdict(False, f"removes only {total} at its best fit (every parameter refitted "
                              f"from several starts; {channels}; "
                              f"{100 * opts.min_misfit_share:.0f} % needed): the misfit is "
                              "something else", partial=True)
    return Verdict(True, f"held-out SSE -{100 * gain:.1f} %, removes {total} ({channels}), "
                         f"noise test p = {p:.2g}, dBIC = {delta_bic:+.1f}")


def _pct(v: float) -> str:
    return f"{100 * v:.0f} %" if math.isfinite(v) else "-"


def accept(c: CandidateResult, opts: CandidateOptions) -> Verdict:
    """:func:`verdict` for a tested candidate (a screening fit) with a fitted strength above 0."""
    share = MisfitShare(c.misfit_share, c.misfit_share_current, c.misfit_share_lift)
    v = verdict(c.val_gain, c.noise_p, c.delta_bic, share, opts, at_best_fit=False)
    if v.ok and c.strength <= 0:
        return Verdict(False, "fitted strength is 0")
    return v


def rejudge(c: CandidateResult, current: FitResult, current_val: Residual,
            opts: CandidateOptions) -> Verdict:
    """:func:`verdict` for candidate ``c`` (a screening fit) against another (better)
    current model."""
    return _judge(c.fit, c.val_residual, current, current_val, 1, opts, at_best_fit=False)


def compare(with_state, without_state, extra_params: int,
            opts: CandidateOptions) -> Verdict:
    """:func:`verdict` for two fitted models (``.fit`` and ``.val_residual``), the one with
    ``extra_params`` more parameters at its best fit: does it pay on held-out data and explain
    a substantial share of the other's misfit?"""
    return _judge(with_state.fit, with_state.val_residual, without_state.fit,
                  without_state.val_residual, extra_params, opts, at_best_fit=True)


def _judge(f1: FitResult, r1: Residual, f0: FitResult, r0: Residual, extra_params: int,
           opts: CandidateOptions, at_best_fit: bool) -> Verdict:
    """:func:`verdict` for model 1 (fit ``f1``, held-out residual ``r1``, ``extra_params``
    more parameters) against model 0; BIC on model 1's observations."""
    gain = 1.0 - r1.sse / r0.sse if r0.sse > 0 else 0.0
    _, p = noise_test(r0, r1)
    _, bic_1 = information_criteria(f1.sse, f1.n_obs, f1.n_eff, extra_params)
    _, bic_0 = information_criteria(f0.sse, f1.n_obs, f1.n_eff, 0)
    return verdict(gain, p, bic_1 - bic_0, misfit_share(r0, r1), opts, at_best_fit=at_best_fit)
