"""The measured-data loop: fit, diagnose, test candidate effects, add while it pays, assess.

:func:`identify` is the whole loop on files; it returns an
:class:`IdentifyResult` whose :meth:`~IdentifyResult.to_dict` is the JSON the
CLI prints. Every error in ``before`` / ``after`` is on held-out data:
the ``--validate`` files, or else every third event of the input
(operating points and brake variants are spread over the events), or, for a
single event, the last third of its record (a time split: the model is
fitted on the first two thirds and must predict the rest).

Stopping rules (no false discoveries): a candidate is added only when it
lowers the held-out SSE by ``min_gain`` *and* significantly (Diebold-Mariano
p < ``alpha``) *and* lowers BIC; no candidate is tried once the held-out
residual is within ``NOISE_RATIO`` of the noise level in every channel
(nothing left to explain).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ecu_emulator.plant import EFFECTS

from .assess import Assessment, _clean, assess
from .candidates import (CandidateOptions, CandidateResult, accept, compare, rejudge,
                         scan_strength,
                         test_candidate)
from .diagnose import Diagnosis, PhaseComparison, compare_in_phase, diagnose, score_tests
from .events import EventSetup, setup_event
from .basefit import fit_base
from .initial import initialise
from .fit import FitResult, Objective, Progress, Weights, fit, identifiable, jacobian
from .measurement import Measurement, read_measurement
from .metrics import lift_plateau, noise_sigma
from .model import ModelSpace, make_space

#: Held-out residual RMS within this factor of the noise: nothing left to explain.
NOISE_RATIO = 1.1
#: Start strengths of the final refit from the prior, as multiples of the candidate's.
REFIT_STRENGTHS = (1.0, 1.5, 0.7)
#: Parameters with a noise-only standard error above this (natural units) are held at the prior.
MAX_SE = 0.05


@dataclass(frozen=True)
class IdentifyOptions:
    """Settings of the loop (defaults are the CLI's)."""

    preset: str = "injector"
    prior: Mapping[str, float] = field(default_factory=dict)
    free: tuple[str, ...] | None = None
    candidates: tuple[str, ...] = tuple(EFFECTS)
    use_lift: bool = True
    max_iter: int = 40
    max_effects: int = 3
    candidate: CandidateOptions = CandidateOptions()
    progress: bool = True
    max_se: float = MAX_SE
    holdout_every: int = 3


@dataclass
class ModelState:
    """A fitted model with its held-out residual and assessment."""

    space: ModelSpace
    fit: FitResult
    val_residual: object
    assessment: Assessment
    diagnosis: Diagnosis
    train_assessment: Assessment | None = None
    train_diagnosis: Diagnosis | None = None


@dataclass
class IdentifyResult:
    files: list[str]
    validation: dict
    weights: Weights
    setups_train: list[EventSetup]
    setups_val: list[EventSetup]
    masks_train: list[np.ndarray]
    masks_val: list[np.ndarray]
    before: ModelState
    after: ModelState
    added_effects: list[str]
    candidates: list[CandidateResult]
    not_identified: dict[str, str]
    poorly_identified: dict[str, str]
    unexplained: bool
    unexplained_reason: str
    notes: list[str]
    wall_s: float
    stop_reason: str
    #: held-out error where the paper's model missed most (its residual's
    #: densest phase), before and after on the same samples
    where_it_showed: PhaseComparison | None = None

    def parameter_table(self, state: ModelState) -> dict[str, dict]:
        sp, f = state.space, state.fit
        out = {}
        for name, spec in sp.specs.items():
            row = {"value": f.values.get(name, sp.values[name]), "unit": spec.unit,
                   "prior": spec.prior, "source": spec.source, "free": name in f.names,
                   "group": spec.group, "description": spec.description}
            if name in f.ci95:
                row["ci95"] = list(f.ci95[name])
                row["se_rel"] = f.se_rel[name]
            out[name] = row
        return out

    def to_dict(self) -> dict:
        after = self.after
        effects = []
        for name in self.added_effects:
            key = f"effect.{name}"
            effects.append({"name": name, "strength": after.fit.values[key],
                            "unit": after.space.specs[key].unit,
                            "ci95": list(after.fit.ci95.get(key, (math.nan, math.nan))),
                            "summary": EFFECTS[name].summary})
        d = {
            "files": self.files,
            "validation": self.validation,
            "noise": {"current_A": self.weights.sigma_i_A, "lift_m": self.weights.sigma_x_m},
            "model": after.space.preset,
            "added_effects": list(self.added_effects),
            "effects": effects,
            "before": self.before.assessment.to_dict(),
            "after": after.assessment.to_dict(),
            "before_train": (self.before.train_assessment.to_dict()
                             if self.before.train_assessment else None),
            "after_train": after.train_assessment.to_dict() if after.train_assessment else None,
            "unexplained": bool(self.unexplained),
            "unexplained_reason": self.unexplained_reason,
            "stop_reason": self.stop_reason,
            "not_identified": self.not_identified,
            "poorly_identified": self.poorly_identified,
            "parameters": self.parameter_table(after),
            "parameters_before": self.parameter_table(self.before),
            "candidates": [c.to_dict() for c in self.candidates],
            "diagnosis_before": self.before.diagnosis.to_dict(),
            "diagnosis_after": after.diagnosis.to_dict(),
            "diagnosis_before_train": (self.before.train_diagnosis.to_dict()
                                       if self.before.train_diagnosis else None),
            "diagnosis_after_train": (after.train_diagnosis.to_dict()
                                      if after.train_diagnosis else None),
            "fit": {"before": _fit_summary(self.before.fit), "after": _fit_summary(after.fit)},
            "where_it_showed": (self.where_it_showed.to_dict()
                                if self.where_it_showed is not None else None),
            "notes": self.notes,
            "wall_s": self.wall_s,
        }
        return _clean(d)


def _fit_summary(f: FitResult) -> dict:
    return {"free": list(f.names), "nfev": f.nfev, "njev": f.njev, "success": f.success,
            "message": f.message, "sse_per_sample": f.sse / max(f.n_obs, 1), "n_obs": f.n_obs,
            "n_eff": f.n_eff, "aic": f.aic, "bic": f.bic, "wall_s": f.wall_s}


class IdentifyError(ValueError):
    """Input the loop cannot work with (one-line message)."""


def load_setups(paths: Sequence[str | Path], t_ref_C: float) -> tuple[list[EventSetup], list[str]]:
    """Read measurement files and prepare their events (raises MeasurementFormatError / EventError)."""
    setups: list[EventSetup] = []
    notes: list[str] = []
    for path in paths:
        m: Measurement = read_measurement(path)
        name = Path(path).name
        for ev in m.events:
            s = setup_event(ev, name, t_ref_C)
            setups.append(s)
            for note in s.notes:
                line = f"{name}: {note}"
                if line not in notes:
                    notes.append(line)
    return setups, notes


def split(setups: list[EventSetup], every: int) -> tuple[list[int], list[int]]:
    """Indices (train, held-out): every ``every``-th event from the second one is held out."""
    n = len(setups)
    if n == 2:
        return [0], [1]
    val = [k for k in range(n) if k % every == 1]
    train = [k for k in range(n) if k % every != 1]
    return train, val


def estimate_weights(setups: Sequence[EventSetup]) -> Weights:
    """Noise levels of current and lift, pooled over events (median), with a floor.

    The floor (1e-4 of the signal's range) keeps noise-free data (a simulation
    table) from getting infinite weight.
    """
    si = [noise_sigma(s.i_A, s.t_s) for s in setups]
    si = [v for v in si if math.isfinite(v)]
    i_range = max(float(np.ptp(s.i_A)) for s in setups)
    sigma_i = max(float(np.median(si)) if si else 0.0, 1e-4 * i_range, 1e-6)
    sx, x_range = [], 0.0
    for s in setups:
        if s.has_lift:
            m = s.lift_mask
            v = noise_sigma(s.lift_m[m], s.t_s[m])
            if math.isfinite(v):
                sx.append(v)
            x_range = max(x_range, float(np.ptp(s.lift_m[m])))
    sigma_x = max(float(np.median(sx)) if sx else 0.0, 1e-4 * x_range, 1e-9)
    return Weights(sigma_i, sigma_x)


def initialise_from_data(space: ModelSpace, setups: Sequence[EventSetup],
                         masks: Sequence[np.ndarray] | None = None) -> list[str]:
    """Start values the (training) data give directly: stroke from the lift plateau, coil
    resistance from a settled current. Only samples in ``masks`` are used. Returns notes."""
    notes = []
    masks = list(masks) if masks is not None else [np.ones(s.t_s.size, bool) for s in setups]
    plateaus = [lift_plateau(s.lift_m[s.lift_mask & m]) for s, m in zip(setups, masks)
                if s.has_lift and (s.lift_mask & m).any()]
    plateaus = [p for p in plateaus if math.isfinite(p) and p > 0]
    spec = space.specs["mechanics.stroke_m"]
    if plateaus and "mechanics.stroke_m" in space.free:
        stroke = float(np.median(plateaus))
        if spec.lo <= stroke <= spec.hi:
            space.values["mechanics.stroke_m"] = stroke
            notes.append(f"start value of the stroke from the lift plateau: {stroke * 1e3:.4g} mm")
    r20s = []
    t_ref = space.base.coil.t_ref_C
    for s, m in zip(setups, masks):
        on = (s.t_s < s.t_off_s) & m
        if s.pattern.brake_open is not None:
            on &= s.t_s > s.pattern.brake_open.t_p_s + s.pattern.brake_open.t_b_s
        t, i = s.t_s[on], s.i_A[on]
        if t.size < 20:
            continue
        tail = t >= t[0] + 0.8 * (t[-1] - t[0])
        if np.count_nonzero(tail) < 5:
            continue
        i_tail = i[tail]
        slope = np.polyfit(t[tail], i_tail, 1)[0] * (t[-1] - t[0])
        if abs(slope) < 0.01 * abs(i_tail.mean()) and i_tail.mean() > 0:
            r = s.op.u_supply_V / float(i_tail.mean())
            r20s.append(r * (234.5 + t_ref) / (234.5 + s.op.coil_temp_C))
    spec = space.specs["coil.r20_ohm"]
    if r20s and "coil.r20_ohm" in space.free:
        r20 = float(np.median(r20s))
        if spec.lo <= r20 <= spec.hi:
            space.values["coil.r20_ohm"] = r20
            notes.append(f"start value of the coil resistance from the settled current: "
                         f"{r20:.4g} ohm at {t_ref:g} degC")
    return notes


def _state(space: ModelSpace, f: FitResult, val: Objective, val_setups, val_masks,
           weights: Weights, train: Objective | None = None) -> ModelState:
    space = space.copy()
    space.values = dict(f.values)
    vr = val.at(f.values)
    a = assess(val_setups, vr.predictions, val_masks)
    d = diagnose(val_setups, vr, weights, val_masks)
    state = ModelState(space, f, vr, a, d)
    if train is not None and f.residual is not None:
        state.train_assessment = assess(train.setups, f.residual.predictions, train.masks)
        state.train_diagnosis = diagnose(train.setups, f.residual, weights, train.masks)
    return state


def _at_noise(d: Diagnosis) -> bool:
    return d.current_ratio <= NOISE_RATIO and (d.lift_ratio is None or d.lift_ratio <= NOISE_RATIO)


def identify(files: Sequence[str | Path], validate: Sequence[str | Path] = (),
             options: IdentifyOptions = IdentifyOptions(), console=None) -> IdentifyResult:
    """Run the loop on measurement files (see the module docstring)."""
    t_start = time.perf_counter()
    opts = options
    space = make_space(opts.preset, opts.prior, opts.free)
    t_ref = space.base.coil.t_ref_C
    setups, notes = load_setups(files, t_ref)
    if not setups:
        raise IdentifyError("no events in the input files")
    if validate:
        val_setups, vnotes = load_setups(validate, t_ref)
        notes += [n for n in vnotes if n not in notes]
        train_setups = setups
        train_masks = [np.ones(s.t_s.size, bool) for s in train_setups]
        val_masks = [np.ones(s.t_s.size, bool) for s in val_setups]
        validation = {"mode": "files", "files": [str(p) for p in validate],
                      "events": [s.label for s in val_setups]}
    elif len(setups) == 1:
        s = setups[0]
        t_split = s.t_s[0] + (2.0 / 3.0) * (s.t_s[-1] - s.t_s[0])
        train_setups, val_setups = [s], [s]
        train_masks, val_masks = [s.t_s <= t_split], [s.t_s > t_split]
        validation = {"mode": "time-split", "t_split_s": float(t_split), "events": [s.label],
                      "note": "one event only: fitted on the first two thirds of the record, "
                              "errors on the last third"}
        notes.append(f"one event only: held-out data are the last third of the record "
                     f"(after {t_split * 1e3:.4g} ms)")
    else:
        tr_idx, val_idx = split(setups, opts.holdout_every)
        train_setups = [setups[k] for k in tr_idx]
        val_setups = [setups[k] for k in val_idx]
        train_masks = [np.ones(s.t_s.size, bool) for s in train_setups]
        val_masks = [np.ones(s.t_s.size, bool) for s in val_setups]
        validation = {"mode": "events", "events": [s.label for s in val_setups],
                      "train_events": [s.label for s in train_setups]}
    use_lift = opts.use_lift and any(s.has_lift for s in train_setups)
    if not use_lift:
        notes.append("no lift recorded: fitted on the coil current only")
    weights = estimate_weights(train_setups)
    notes += initialise(space, train_setups, train_masks, weights.sigma_i_A, weights.sigma_x_m)
    train = Objective(space, train_setups, weights, use_lift, train_masks)
    val = Objective(space, val_setups, weights, use_lift, val_masks)

    not_identified: dict[str, str] = {}
    with Progress(opts.progress, console) as progress:
        # --- which parameters these data can fix
        free = list(space.free)
        J0, _ = jacobian(train, free, space.values)
        keep, dropped = identifiable(J0, free, opts.max_se)
        for name, se in dropped.items():
            why = ("no influence on the recorded signals" if not math.isfinite(se) else
                   f"standard error {100 * se:.0f} % of its value even without model error")
            not_identified[name] = f"held at the prior {space.values[name]:.4g} " \
                                   f"{space.specs[name].unit} ({why})"
        # --- baseline: the paper's model
        prior_values = {n: space.values[n] for n in keep}
        base = fit_base(train, keep, max_iter=opts.max_iter, progress=progress)
        space = base.space
        val.space = space
        base_fit = base.fit
        notes += base.notes
        before = _state(space, base_fit, val, val_setups, val_masks, weights, train)
        current = before
        candidates: list[CandidateResult] = []
        added: list[str] = []
        stop_reason = ""
        pool = [c for c in opts.candidates if c in EFFECTS]
        round_no, retries = 1, 0
        while True:
            if round_no > opts.max_effects:
                stop_reason = f"reached the limit of {opts.max_effects} added effects"
                break
            remaining = [c for c in pool if c not in added]
            if not remaining:
                stop_reason = "every candidate is in the model"
                break
            if _at_noise(current.diagnosis):
                stop_reason = ("held-out residual is at the noise level: nothing left to explain"
                               if not added else "held-out residual is at the noise level")
                if not added and not any(c.round == round_no for c in candidates):
                    # still report what each candidate would do (never added)
                    candidates += _test_all(remaining, round_no, current, train, val, opts,
                                            progress, report_only=True)
                break
            tested = _test_all(remaining, round_no, current, train, val, opts, progress,
                               prior_start=prior_values)
            candidates += tested
            good = [c for c in tested if c.accepted]
            if not good:
                stop_reason = "no candidate improves the held-out error significantly"
                break
            best = max(good, key=lambda c: c.val_gain)
            # control: the current model (without the candidate) refitted from the
            # candidate's solution. The extra parameter may only have led the fit
            # out of a local minimum; then the current model does as well there.
            eff_key = f"effect.{best.name}"
            train.space = val.space = current.space
            ctrl_start = {k: v for k, v in best.fit.values.items() if k != eff_key}
            ctrl = fit(train, current.fit.names, start=ctrl_start, max_iter=opts.max_iter,
                       progress=progress, label=f"  control: current model from {best.name}'s "
                                                "solution")
            if ctrl.sse < current.fit.sse:
                ctrl_state = _state(current.space, ctrl, val, val_setups, val_masks, weights,
                                    train)
                if not added:
                    before = ctrl_state          # the paper's model, at its best fit found
                current = ctrl_state
                ok, why = rejudge(best, ctrl, ctrl_state.val_residual, opts.candidate)
                train.space = val.space = current.space
                if not ok:
                    best.accepted = False
                    best.reason = (f"the model without it, refitted from its solution, does as "
                                   f"well ({why}): a better fit, not the effect")
                    retries += 1
                    if retries > 2:
                        stop_reason = "candidates only led the fit to better minima"
                        break
                    continue                     # test the candidates again on the better fit
            added.append(best.name)
            # full refit of every baseline parameter and every added effect from
            # several starts: the candidate's solution (where the baseline parameters
            # had absorbed the effect) and the prior with the candidate's strengths
            # scaled by REFIT_STRENGTHS (the bounce dynamics have local minima in the
            # damping that a start with too little of the effect falls into)
            sp = current.space.copy()
            for name in added:
                if f"effect.{name}" not in sp.specs:
                    sp.add_effect(name, best.fit.values.get(f"effect.{name}", 0.0), free=False)
            sp.values = dict(current.fit.values) | dict(best.fit.values)
            names = list(keep) + [f"effect.{n}" for n in added]
            train.space = val.space = sp
            starts = [("candidate's solution", sp.values)]
            for factor in REFIT_STRENGTHS:
                spec = sp.specs[eff_key]
                st = dict(space.values) | {f"effect.{n}": sp.values[f"effect.{n}"] for n in added}
                st[eff_key] = float(np.clip(factor * sp.values[eff_key], spec.lo, spec.hi))
                starts.append((f"prior, {best.name} x{factor:g}", st))
            best_state = _state(sp, best.fit, val, val_setups, val_masks, weights, train)
            best_sse = best.fit.sse
            for what, start in starts:
                refit = fit(train, names, start=start, max_iter=opts.max_iter, progress=progress,
                            label=f"refit with {', '.join(added)} from the {what}")
                if refit.sse < best_sse:
                    best_sse = refit.sse
                    best_state = _state(sp, refit, val, val_setups, val_masks, weights, train)
            # backward check: without the new effect, refitted from the final solution,
            # is the model as good on held-out data? (a multi-start may have found a
            # basin where the effect is no longer needed)
            without = current.space
            train.space = val.space = without
            back = fit(train, current.fit.names, start={k: v for k, v in best_state.fit.values.items()
                                                        if k != eff_key},
                       max_iter=opts.max_iter, progress=progress,
                       label=f"  control: refit without {best.name}")
            back_state = _state(without, back, val, val_setups, val_masks, weights, train)
            ok, why = compare(best_state, back_state, 1, opts.candidate)
            if not ok:
                added.pop()
                best.accepted = False
                best.reason = (f"dropped after the refit: without it the model does as well "
                               f"({why})")
                if back.sse < current.fit.sse:
                    if not added:
                        before = back_state
                    current = back_state
                retries += 1
                if retries > 2:
                    stop_reason = "candidates only led the fit to better minima"
                    break
                continue
            current = best_state
            train.space = val.space = current.space
            round_no += 1
            retries = 0
            # a candidate must beat the current model fitted further with the same
            # budget, not a fit that was merely stopped early
            cont = fit(train, current.fit.names, start=current.fit.values,
                       max_iter=opts.candidate.max_iter, progress=progress,
                       label="  control: current model, refitted")
            if cont.sse < current.fit.sse:
                current = _state(current.space, cont, val, val_setups, val_masks, weights, train)
    after = current
    # --- identifiability at the end
    poorly: dict[str, str] = {}
    for name, se in after.fit.se_rel.items():
        spec = after.space.specs[name]
        if spec.log and se > math.log(1.5) / 1.96:
            poorly[name] = f"95 % interval wider than x/÷1.5 (se {100 * se:.0f} %)"
        elif not spec.log and 1.96 * se * spec.scale > abs(after.fit.values[name]):
            poorly[name] = "95 % interval includes 0"
    d = after.diagnosis
    unexplained = bool(d.structured)
    if unexplained:
        reason = (f"held-out residual {d.current_ratio:.2g}x (current)"
                  + (f", {d.lift_ratio:.2g}x (lift)" if d.lift_ratio is not None else "")
                  + " its noise level and not white; no candidate of the library explains it"
                  + (f" beyond {', '.join(added)}" if added else ""))
    else:
        reason = ""
    if not use_lift:
        for name in ("mechanics.k_res_upper", "mechanics.k_res_lower", "mechanics.stroke_m",
                     "mechanics.mass_kg", "mechanics.k_damping_Ns_per_m"):
            if name in after.fit.names and name not in poorly and name not in not_identified:
                se = after.fit.se_rel.get(name, 0.0)
                if se > 0.1:
                    poorly[name] = f"current only: standard error {100 * se:.0f} %"
    where = None
    if before.diagnosis.dominant_phase:
        where = compare_in_phase(val_setups, before.val_residual.predictions,
                                 after.val_residual.predictions, before.diagnosis.dominant_phase,
                                 weights, val_masks)
    return IdentifyResult(
        files=[str(f) for f in files], validation=validation, weights=weights,
        setups_train=train_setups, setups_val=val_setups, masks_train=train_masks,
        masks_val=val_masks, before=before, after=after, added_effects=added,
        candidates=candidates, not_identified=not_identified, poorly_identified=poorly,
        unexplained=unexplained, unexplained_reason=reason, notes=notes,
        wall_s=time.perf_counter() - t_start, stop_reason=stop_reason, where_it_showed=where)


def _test_all(names: Sequence[str], round_no: int, current: ModelState, train: Objective,
              val: Objective, opts: IdentifyOptions, progress: Progress | None,
              report_only: bool = False,
              prior_start: Mapping[str, float] | None = None) -> list[CandidateResult]:
    """Test every candidate on top of ``current``; mark the accepted ones."""
    out = []
    base_space = current.space
    cols, starts, spaces = {}, {}, {}
    for name in names:
        sp = base_space.copy()
        sp.add_effect(name, 0.0, free=False)
        sp.values = dict(current.fit.values) | {f"effect.{name}": 0.0}
        train.space = sp
        start, _, col, _ = scan_strength(train, sp.values, name)
        cols[name], starts[name], spaces[name] = col, start, sp
    r = current.fit.fun
    scores = score_tests(current.fit.jac, r, cols)
    current.diagnosis.scores = dict(scores)
    for name in sorted(names, key=lambda n: -scores[n]):
        sp = spaces[name]
        if not np.any(cols[name]):
            out.append(CandidateResult(
                name=name, round=round_no, strength=0.0, ci95=(0.0, 0.0),
                unit=sp.specs[f"effect.{name}"].unit, key_params=(), score=0.0,
                train_sse=current.fit.sse, val_sse=current.val_residual.sse, val_gain=0.0,
                noise_z=0.0, noise_p=1.0, dm_stat=0.0, dm_p=1.0, delta_bic=0.0, delta_aic=0.0,
                accepted=False, reason="no influence on these data (the effect cannot act in "
                                       "what was recorded)"))
            continue
        train.space = sp
        val.space = sp
        c = test_candidate(name, round_no, train, val, current.fit, current.val_residual,
                           scores[name], cols[name], starts[name], opts.candidate, progress,
                           prior_start=prior_start)
        if report_only:
            c.accepted, c.reason = False, "not tried for adding: residual already at the noise level"
        else:
            c.accepted, c.reason = accept(c, opts.candidate)
        out.append(c)
    train.space = base_space
    val.space = base_space
    return out
