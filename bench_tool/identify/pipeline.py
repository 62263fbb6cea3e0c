"""The measured-data loop: fit, diagnose, test candidate effects, add while it pays, assess.

:func:`identify` is the whole loop on files; it returns an
:class:`IdentifyResult` whose :meth:`~IdentifyResult.to_dict` is the JSON the
CLI prints. Every error in ``before`` / ``after`` is on held-out data:
the ``--validate`` files, or else every third event of the input
(operating points and brake variants are spread over the events), or, for a
single event, the last third of its record (a time split: the model is
fitted on the first two thirds and must predict the rest).

The magnetic description (:data:`.initial.MAGNETIC_VARIANTS`) is first chosen on
the static psi-i points (:func:`.initial.choose_magnetics`); where the base fit
with it leaves the held-out data above the noise, the base fit is run with the
other descriptions too and the held-out SSE decides (:func:`fit_paper_model`).

Stopping rules (no false discoveries): a candidate is added only when it
lowers the held-out SSE by ``min_gain`` *and* significantly (noise test
p < ``alpha``) *and* lowers BIC *and* removes a substantial share of the
held-out misfit above the noise (:func:`.candidates.verdict`); a candidate
that fails only the last is reported as the best partial one and the result
stays unexplained; no candidate is tried once the held-out
residual is within ``NOISE_RATIO`` of the noise level in every channel
(nothing left to explain).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from ecu_emulator.plant import EFFECTS

from .assess import Assessment, _clean, assess
from .candidates import (SHAPES, CandidateOptions, CandidateResult, Verdict, accept, compare,
                         rejudge, scan_strength, test_candidate)
from .diagnose import Diagnosis, PhaseComparison, compare_in_phase, diagnose, score_tests
from .events import EventSetup, OffStage, setup_event
from .basefit import LHS_STARTS, StartRecord, fit_base, lhs_starts, multi_start
from .initial import MAGNETIC_VARIANTS, initialise
from .fit import (FitResult, Objective, Progress, Weights, consider, fit, identifiable,
                  jacobian, weak_directions)
from .measurement import Measurement, read_measurement
from .metrics import noise_sigma
from .model import DRIVES, SINGLE_IRON_SCALE, ModelError, ModelSpace, make_space

#: A richer magnetic description must cut the held-out SSE of the base fit by this share.
DESCRIPTION_GAIN = 0.05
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
    channels: Mapping[str, object] | None = None  # MDF channel map (see identify.mdf)
    #: how the model's coil is driven: one of :data:`.model.DRIVES`
    drive: str = "recorded"
    #: start values and boxes from the data (:mod:`.initial`); False: the preset's
    from_data: bool = True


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
    #: the base fit's starts (:attr:`BaseStage.starts`)
    base_fit: dict = field(default_factory=dict)
    #: the best partial candidate of the last round (:func:`best_partial`), if any
    partial_candidate: str | None = None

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
                            "shape": dict(after.space.effect_shapes.get(name, {})),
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
            "partial_candidate": self.partial_candidate,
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
            "base_fit": self.base_fit,
            "where_it_showed": (self.where_it_showed.to_dict()
                                if self.where_it_showed is not None else None),
            "notes": self.notes,
            "wall_s": self.wall_s,
        }
        return _clean(d)


def _fit_summary(f: FitResult) -> dict:
    return {"free": list(f.names), "nfev": f.nfev, "njev": f.njev, "success": f.success,
            "message": f.message, "sse_per_sample": f.sse_per_sample, "n_obs": f.n_obs,
            "n_eff": f.n_eff, "aic": f.aic, "bic": f.bic, "wall_s": f.wall_s,
            "interval_method": f.interval_method, "interval_quantile": f.quantile,
            "considered": list(f.considered)}


class IdentifyError(ValueError):
    """Input the loop cannot work with (one-line message)."""


def load_setups(paths: Sequence[str | Path], t_ref_C: float,
                channels: Mapping[str, object] | None = None) -> tuple[list[EventSetup], list[str]]:
    """Read measurement files and prepare their events (raises MeasurementFormatError / EventError)."""
    setups: list[EventSetup] = []
    notes: list[str] = []
    for path in paths:
        m: Measurement = read_measurement(path, channels)
        name = Path(path).name
        mine = [setup_event(ev, name, t_ref_C) for ev in m.events]
        setups.extend(mine)
        for s in mine:
            for note in s.notes:
                line = f"{name}: {note}"
                if line not in notes:
                    notes.append(line)
        note = off_stage_note(mine)
        if note:
            notes.append(f"{name}: {note}")
    return setups, notes


def off_stage_note(setups: Sequence[EventSetup]) -> str:
    """What the events' off-state sense stage read from the data is (median over events)."""
    stages = [s.off_stage for s in setups if s.off_stage is not None]
    if not stages:
        return ""
    clamps = [st.u_clamp_V for st in stages if st.u_clamp_V is not None]
    median = OffStage(float(np.median([st.u_sense_V for st in stages])),
                      float(np.median([st.r_sense_ohm for st in stages])),
                      float(np.median(clamps)) if clamps else None)
    return f"{median.describe()} (median of {len(stages)} of {len(setups)} events; " \
           "with --drive sense-stage it drives the model while the supply is off)"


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


def _state(space: ModelSpace, f: FitResult, data: "LoopData", train: Objective | None = None) -> ModelState:
    """A fitted model judged on the held-out data (and, with ``train``, on the training data)."""
    space = space.copy()
    space.values = dict(f.values)
    val = data.objective(space, held_out=True)
    vr = val.at(f.values)
    a = assess(data.val_setups, vr.predictions, data.val_masks)
    d = diagnose(data.val_setups, vr, data.weights, data.val_masks)
    state = ModelState(space, f, vr, a, d)
    if train is not None and f.residual is not None:
        state.train_assessment = assess(train.setups, f.residual.predictions, train.masks)
        state.train_diagnosis = diagnose(train.setups, f.residual, data.weights, train.masks)
    return state


def _at_noise(d: Diagnosis) -> bool:
    return d.current_ratio <= NOISE_RATIO and (d.lift_ratio is None or d.lift_ratio <= NOISE_RATIO)


# --------------------------------------------------------------------------- stage 0: data


@dataclass
class LoopData:
    """The events of one run, split into training and held-out data, with their noise levels."""

    files: list[str]
    validation: dict
    train_setups: list[EventSetup]
    val_setups: list[EventSetup]
    train_masks: list[np.ndarray]
    val_masks: list[np.ndarray]
    weights: Weights
    use_lift: bool
    notes: list[str]

    def objective(self, space: ModelSpace, held_out: bool = False) -> Objective:
        """The training (or held-out) objective of a model space."""
        if held_out:
            return Objective(space, self.val_setups, self.weights, self.use_lift, self.val_masks)
        return Objective(space, self.train_setups, self.weights, self.use_lift, self.train_masks)


def prepare(files: Sequence[str | Path], validate: Sequence[str | Path], opts: IdentifyOptions,
            t_ref_C: float) -> LoopData:
    """Read the files and split them into training and held-out data (module docstring)."""
    setups, notes = load_setups(files, t_ref_C, opts.channels)
    if not setups:
        raise IdentifyError("no events in the input files")
    if validate:
        val_setups, vnotes = load_setups(validate, t_ref_C, opts.channels)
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
    return LoopData([str(f) for f in files], validation, train_setups, val_setups, train_masks,
                    val_masks, estimate_weights(train_setups), use_lift, notes)


# --------------------------------------------------------------------------- stage 1: initialise


def initialise_space(data: LoopData, opts: IdentifyOptions) -> tuple[ModelSpace, list[str]]:
    """The preset's model space with start values and boxes from the training data."""
    space = make_space(opts.preset, opts.prior, opts.free)
    space.drive = opts.drive
    notes = []
    if opts.drive not in DRIVES:
        raise ModelError(f"unknown drive {opts.drive!r}; known: {', '.join(DRIVES)}")
    if opts.drive == "recorded":
        notes.append("the model's coil is driven with the recorded coil voltage (the power "
                     "stage plays no part)")
    elif opts.drive == "sense-stage":
        notes.append("the model's coil is driven with the recorded coil voltage while the "
                     "supply is on and by the sense stage read from the data while it is off")
    if opts.from_data:
        notes += initialise(space, data.train_setups, data.train_masks, data.weights.sigma_i_A,
                            data.weights.sigma_x_m, data.val_setups, data.val_masks)
    return space, notes


# --------------------------------------------------------------------------- stage 2: base fit


@dataclass
class BaseStage:
    """The paper's model fitted: its state, the parameters it fits, what it could not fix."""

    state: ModelState
    keep: list[str]
    not_identified: dict[str, str]
    on_bound: dict[str, str]
    prior_values: dict[str, float]
    notes: list[str]
    #: every value at the start of the base fit (the data's start values)
    start_values: dict[str, float] = field(default_factory=dict)
    #: the base fit's starts and the spread of their SSE (:meth:`.basefit.BaseFit.starts_summary`)
    starts: dict = field(default_factory=dict)


def screen_parameters(space: ModelSpace, data: LoopData, max_se: float) -> tuple[list[str], dict[str, str]]:
    """The free parameters these data can fix (noise-only standard errors at the start values)."""
    free = list(space.free)
    J0, _ = jacobian(data.objective(space), free, space.values)
    keep, dropped = identifiable(J0, free, max_se)
    held = {}
    for name, se in dropped.items():
        why = ("no influence on the recorded signals" if not math.isfinite(se) else
               f"standard error {100 * se:.0f} % of its value even without model error")
        held[name] = f"held at the start value {space.values[name]:.4g} " \
                     f"{space.specs[name].unit} ({why})"
    return keep, held


def fit_paper_model(space: ModelSpace, data: LoopData, opts: IdentifyOptions,
                    progress: Progress) -> BaseStage:
    """The base fit (:func:`fit_description`) with the magnetic description the static
    psi-i fit chose; where that leaves the held-out data above the noise, with each
    other description of :attr:`.model.ModelSpace.magnetic_descriptions` too, and the
    one with the lowest held-out SSE is kept (a richer one of
    :data:`.initial.MAGNETIC_VARIANTS` only when it cuts it by :data:`DESCRIPTION_GAIN`)."""
    stage = fit_description(space, data, opts, progress)
    others = {v: d for v, d in space.magnetic_descriptions.items() if v != space.magnetic_variant}
    if _at_noise(stage.state.diagnosis) or not others:
        return stage
    fitted = {space.magnetic_variant: stage}
    for variant, desc in others.items():
        alt = space.copy()
        alt.set_magnetics(desc)
        fitted[variant] = fit_description(alt, data, opts, progress)
    sse = {v: st.state.val_residual.sse / max(st.state.val_residual.n, 1)
           for v, st in fitted.items()}
    order = [v for v in MAGNETIC_VARIANTS if v in fitted]
    chosen = order[0]
    for v in order[1:]:
        if sse[v] < (1 - DESCRIPTION_GAIN) * sse[chosen]:
            chosen = v
    best = fitted[chosen]
    best.starts["held_out_sse_per_sample_by_description"] = sse
    # the base stage's cost is every description's fit, not only the chosen one's
    for key in ("wall_s", "cpu_s"):
        best.starts[f"{key}_all_descriptions"] = sum(st.starts.get(key, 0.0)
                                                     for st in fitted.values())
    best.notes.append(
        f"magnetic description chosen on the held-out events after a base fit with each "
        f"(the static psi-i fit chose {space.magnetic_variant}): held-out SSE/n "
        + ", ".join(f"{v} {sse[v]:.3g}" for v in order) + f"; chosen: {chosen}")
    return best


def fit_description(space: ModelSpace, data: LoopData, opts: IdentifyOptions,
                    progress: Progress) -> BaseStage:
    """Screen the parameters, then the staged base fit (:func:`.basefit.fit_base`)."""
    keep, held = screen_parameters(space, data, opts.max_se)
    prior_values = {n: space.values[n] for n in keep}
    train = data.objective(space)
    base = fit_base(train, keep, max_iter=opts.max_iter, progress=progress)
    state = _state(base.space, base.fit, data, train)
    notes = list(base.notes)
    for name, side in base.on_bound.items():
        notes.append(f"{name} ends on its {side} bound "
                     f"({state.space.specs[name].lo if side == 'lower' else state.space.specs[name].hi:.4g}"
                     f" {state.space.specs[name].unit}) even in the widened box: no interval")
    return BaseStage(state, keep, held, base.on_bound, prior_values, notes, dict(space.values),
                     base.starts_summary())


# --------------------------------------------------------------------------- stage 3-5: effects


@dataclass
class Search:
    """State of the effect search: the current model and what was tried."""

    before: ModelState
    current: ModelState
    candidates: list[CandidateResult] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    #: candidates judged partial at their best fit (not tried again)
    partial: list[str] = field(default_factory=list)
    stop_reason: str = ""
    round_no: int = 1
    retries: int = 0


def stop_reason_before_round(search: Search, pool: Sequence[str], opts: IdentifyOptions) -> str:
    """Why no further round is run ('' to go on)."""
    if search.round_no > opts.max_effects:
        return f"reached the limit of {opts.max_effects} added effects"
    if not [c for c in pool if c not in search.added + search.partial]:
        return ("every candidate is in the model" if not search.partial else
                "every candidate is in the model or explains only part of the misfit")
    if _at_noise(search.current.diagnosis):
        return ("held-out residual is at the noise level: nothing left to explain"
                if not search.added else "held-out residual is at the noise level")
    return ""


class _Variant(NamedTuple):
    """One shape setting of a candidate, scanned (:func:`.candidates.scan_strength`)."""

    shape: dict[str, float]
    space: ModelSpace
    start: float                #: the scan's start strength
    column: np.ndarray          #: the effect's sensitivity column (score test)
    scan_sse: float


def test_candidates(names: Sequence[str], round_no: int, current: ModelState, data: LoopData,
                    opts: IdentifyOptions, progress: Progress | None, report_only: bool = False,
                    prior_start: Mapping[str, float] | None = None) -> list[CandidateResult]:
    """Test every candidate on top of ``current``; mark the accepted ones. A candidate with
    shape settings (:data:`.candidates.SHAPES`) is tested with each; the variant with the
    lowest training SSE stands for it."""
    out = []
    variants: dict[str, list[_Variant]] = {}
    cols = {}
    for name in names:
        for shape in SHAPES.get(name, ({},)):
            sp = current.space.copy()
            sp.add_effect(name, 0.0, free=False)
            if shape:
                sp.effect_shapes[name] = dict(shape)
            sp.values = dict(current.fit.values) | {f"effect.{name}": 0.0}
            start, sse, col, _ = scan_strength(data.objective(sp), sp.values, name)
            variants.setdefault(name, []).append(_Variant(dict(shape), sp, start, col, sse))
        # the score test (the order of testing) with the variant the scan liked best
        cols[name] = min(variants[name], key=lambda v: v.scan_sse).column
    scores = score_tests(current.fit.jac, current.fit.fun, cols)
    current.diagnosis.scores = dict(scores)
    for name in sorted(names, key=lambda n: -scores[n]):
        if not any(np.any(v.column) for v in variants[name]):
            sp = variants[name][0].space
            out.append(CandidateResult(
                name=name, round=round_no, strength=0.0, ci95=(0.0, 0.0),
                unit=sp.specs[f"effect.{name}"].unit, key_params=(), score=0.0,
                train_sse=current.fit.sse, val_sse=current.val_residual.sse, val_gain=0.0,
                noise_z=0.0, noise_p=1.0, dm_stat=0.0, dm_p=1.0, delta_bic=0.0, delta_aic=0.0,
                accepted=False, reason="no influence on these data (the effect cannot act in "
                                       "what was recorded)"))
            continue
        c = None
        for v in variants[name]:
            if not np.any(v.column):
                continue
            got = test_candidate(name, round_no, data.objective(v.space),
                                 data.objective(v.space, held_out=True), current.fit,
                                 current.val_residual, scores[name], v.column, v.start,
                                 opts.candidate, progress, prior_start=prior_start)
            got.shape = v.shape
            if c is None or got.train_sse < c.train_sse:
                c = got
        assert c is not None            # some variant has an influence (checked above)
        if report_only:
            c.accepted, c.reason = False, "not tried for adding: residual already at the noise level"
        else:
            c.accepted, c.reason, c.partial = accept(c, opts.candidate)
        out.append(c)
    return out


def control_fit(best: CandidateResult, search: Search, data: LoopData, opts: IdentifyOptions,
                progress: Progress) -> bool:
    """The current model (without the candidate) refitted from the candidate's solution.

    The extra parameter may only have led the fit out of a local minimum; then
    the current model does as well there. Updates ``search`` with the better
    fit; returns False when the candidate no longer pays against it.
    """
    eff_key = f"effect.{best.name}"
    current = search.current
    train = data.objective(current.space)
    start = {k: v for k, v in best.fit.values.items() if k != eff_key}
    ctrl = fit(train, current.fit.names, start=start, max_iter=opts.max_iter, progress=progress,
               label=f"  control: current model from {best.name}'s solution")
    if not ctrl.sse < current.fit.sse:
        return True
    state = _state(current.space, ctrl, data, train)
    if not search.added:
        search.before = state          # the paper's model, at its best fit found
    search.current = state
    v = rejudge(best, ctrl, state.val_residual, opts.candidate)
    if not v.ok:
        best.accepted = False
        best.reason = (f"the model without it, refitted from its solution, does as well "
                       f"({v.reason}): a better fit, not the effect")
    return v.ok


def refit_with(best: CandidateResult, search: Search, base: BaseStage, data: LoopData,
               opts: IdentifyOptions, progress: Progress) -> ModelState:
    """Every baseline parameter and every added effect (``best`` included) refitted from several
    starts: the candidate's solution and the current values with the candidate's strength
    scaled by :data:`REFIT_STRENGTHS` (the bounce dynamics have local minima in the damping
    that a start with too little of the effect falls into), then the base fit's multi-start
    (:func:`.basefit.multi_start`) from a Latin hypercube around the best of those. The
    effect is judged at this fit (the misfit-share rule), so a basin the refit misses costs
    the effect: measured on the foreign benchmark's lift_dependent_gas_force #2 (strength
    0.395 against the truth's 0.408), the four full refits ended where the effect removed
    18 % of the held-out misfit above the noise (and the current got worse)."""
    added = search.added + [best.name]
    eff_key = f"effect.{best.name}"
    sp = search.current.space.copy()
    for name in added:
        if f"effect.{name}" not in sp.specs:
            sp.add_effect(name, best.fit.values.get(f"effect.{name}", 0.0), free=False)
    if best.shape:
        sp.effect_shapes[best.name] = dict(best.shape)
    sp.values = dict(search.current.fit.values) | dict(best.fit.values)
    names = list(base.keep) + [f"effect.{n}" for n in added]
    train = data.objective(sp)
    starts = [("candidate's solution", sp.values)]
    spec = sp.specs[eff_key]
    for factor in REFIT_STRENGTHS:
        st = dict(base.start_values) | {f"effect.{n}": sp.values[f"effect.{n}"] for n in added}
        st[eff_key] = float(np.clip(factor * sp.values[eff_key], spec.lo, spec.hi))
        starts.append((f"start values, {best.name} x{factor:g}", st))
    best_fit = best.fit
    for what, start in starts:
        refit = fit(train, names, start=start, max_iter=opts.max_iter, progress=progress,
                    label=f"refit with {', '.join(added)} from the {what}")
        if refit.sse < best_fit.sse:
            best_fit = refit
    around = lhs_starts(sp, names, best_fit.values, LHS_STARTS, 1.0, "hypercube")
    if around:
        records: list[StartRecord] = []
        refit = multi_start(train, names, around, opts.max_iter, records, progress,
                            what=f"the model with {', '.join(added)}")
        if refit.sse < best_fit.sse:
            best_fit = refit
    return _state(sp, best_fit, data, train)


def backward_check(best: CandidateResult, with_it: ModelState, search: Search, data: LoopData,
                   opts: IdentifyOptions, progress: Progress) -> tuple[Verdict, ModelState]:
    """The model without the new effect refitted from the final solution: is it as good on
    held-out data? (A multi-start may have found a basin where the effect is not needed.)
    The effect is judged against the best fit of the model without it: that refit or the
    current model, whichever has the lower training SSE (a refit that ends in a worse basin
    than the current model would credit the effect with the difference: measured on the
    foreign effect-free #1, whose impact_law "removed" 90 % of the misfit of such a refit
    while the held-out lift rose from 1.19 to 1.30x the noise).
    Returns (the rule's verdict on keeping the effect, the state without it)."""
    eff_key = f"effect.{best.name}"
    without = search.current.space
    train = data.objective(without)
    back = fit(train, search.current.fit.names,
               start={k: v for k, v in with_it.fit.values.items() if k != eff_key},
               max_iter=opts.max_iter, progress=progress,
               label=f"  control: refit without {best.name}")
    back_state = _state(without, back, data, train)
    if not back_state.fit.sse < search.current.fit.sse:
        back_state = search.current
    return compare(with_it, back_state, 1, opts.candidate), back_state


def continue_fit(search: Search, data: LoopData, opts: IdentifyOptions, progress: Progress) -> None:
    """A candidate must beat the current model fitted further with the same budget, not a fit
    that was merely stopped early."""
    current = search.current
    train = data.objective(current.space)
    cont = fit(train, current.fit.names, start=current.fit.values,
               max_iter=opts.candidate.max_iter, progress=progress,
               label="  control: current model, refitted")
    if cont.sse < current.fit.sse:
        search.current = _state(current.space, cont, data, train)


def run_round(search: Search, pool: Sequence[str], base: BaseStage, data: LoopData,
              opts: IdentifyOptions, progress: Progress) -> str:
    """One round: test, control, refit, backward check. Returns a stop reason or ''."""
    remaining = [c for c in pool if c not in search.added + search.partial]
    tested = test_candidates(remaining, search.round_no, search.current, data, opts, progress,
                             prior_start=base.prior_values)
    search.candidates += tested
    good = [c for c in tested if c.accepted]
    if not good:
        partial = best_partial([c for c in search.candidates if c.round == search.round_no])
        if partial is not None:
            return f"no candidate explains enough of the held-out misfit: {partial.name} {partial.reason}"
        return "no candidate improves the held-out error significantly"
    best = max(good, key=lambda c: c.val_gain)
    if not control_fit(best, search, data, opts, progress):
        return _retry(search)
    with_it = refit_with(best, search, base, data, opts, progress)
    v, back_state = backward_check(best, with_it, search, data, opts, progress)
    if not v.ok:
        best.accepted, best.partial = False, v.partial
        best.reason = (v.reason if v.partial else
                       f"dropped after the refit: without it the model does as well ({v.reason})")
        if v.partial:
            search.partial.append(best.name)      # no retry: its best fit was the judge
        if back_state.fit.sse < search.current.fit.sse:
            if not search.added:
                search.before = back_state
            search.current = back_state
        return _retry(search)
    search.added.append(best.name)
    search.current = with_it
    search.round_no += 1
    search.retries = 0
    continue_fit(search, data, opts, progress)
    return ""


def best_partial(candidates: Sequence[CandidateResult]) -> CandidateResult | None:
    """The partial candidate (:attr:`.candidates.CandidateResult.partial`) that removes the
    largest share of the misfit, or None."""
    partial = [c for c in candidates if c.partial]
    return max(partial, key=lambda c: c.misfit_share) if partial else None


def _retry(search: Search) -> str:
    search.retries += 1
    return "candidates only led the fit to better minima" if search.retries > 2 else ""


def search_effects(base: BaseStage, data: LoopData, opts: IdentifyOptions,
                   progress: Progress) -> Search:
    """Add library effects while they pay on held-out data (the module docstring's rules)."""
    search = Search(before=base.state, current=base.state)
    pool = [c for c in opts.candidates if c in EFFECTS]
    while True:
        reason = stop_reason_before_round(search, pool, opts)
        if reason:
            if (_at_noise(search.current.diagnosis) and not search.added
                    and not any(c.round == search.round_no for c in search.candidates)):
                # still report what each candidate would do (never added)
                search.candidates += test_candidates(
                    [c for c in pool if c not in search.added], search.round_no,
                    search.current, data, opts, progress, report_only=True)
            search.stop_reason = reason
            return search
        reason = run_round(search, pool, base, data, opts, progress)
        if reason:
            search.stop_reason = reason
            return search


# --------------------------------------------------------------------------- stage 6: report


#: Mechanical parameters that current-only data fix poorly.
CURRENT_ONLY_WEAK = ("mechanics.k_res_upper", "mechanics.k_res_lower", "mechanics.stroke_m",
                     "mechanics.mass_kg", "mechanics.k_damping_Ns_per_m")
#: Without lift, a standard error (natural units) above this names a parameter.
CURRENT_ONLY_SE = 0.1


def model_error_shows(after: ModelState, use_lift: bool) -> bool:
    """Current only, and the held-out current is above :data:`NOISE_RATIO` x its noise (the
    loop's own "something left to explain"): the model, held values included, is not exact.

    Without lift the data-alone standard errors then stop meaning what they say (measured on
    the current-only copies of foreign injectors #0-#9, the whole loop, i16cur): the
    mechanics reach the current only through the motion's imprint on it, i.e. through the
    magnetic model, and absorb that model's error (#0: mass -77 %, preload -53 %, gas factor
    -52 % with data-alone standard errors of 0.5-2 %); the coil turns trade off against the
    magnetic geometry the model holds (21-372 % off on eight of the nine with the error
    showing, data-alone standard error 0.03-7.5 %, with the held parameters' share 14-42 %).
    Where the held-out current was at the noise (foreign #7, 0.98x; our own plant, 0.94x)
    the mechanics were right (within 1.1 %) and the data-alone errors hold.
    (Tried and dropped: refits of two halves of the events from the fit's solution, and the
    spread of the base fit's polished starts near the best SSE; they named 20-21 of the 42
    parameters more than 20 % off, against 41 for this rule.)"""
    return not use_lift and not _at_noise(after.diagnosis)


def poorly_identified(after: ModelState, use_lift: bool, skip: Mapping[str, str]) -> dict[str, str]:
    """Fitted parameters whose 95 % interval from the data alone is wide (log: beyond x/÷1.5;
    linear: includes 0); the held parameters' share (:func:`.fit.consider`) does not count:
    it says how far the value depends on them, not what these data fix. Except without lift
    when the model's error shows (:func:`model_error_shows`): the held values are then
    known to be off, the data fix a parameter only as far as they fix them, and the whole
    interval (held parameters' share included) judges every fitted parameter."""
    poorly: dict[str, str] = {}
    with_held = model_error_shows(after, use_lift)
    se_of = after.fit.se_rel if with_held else (after.fit.se_data or after.fit.se_rel)
    for name, se in se_of.items():
        spec = after.space.specs[name]
        if spec.log and se > math.log(1.5) / 1.96:
            poorly[name] = f"95 % interval wider than x/÷1.5 (se {100 * se:.0f} %)"
        elif not spec.log and 1.96 * se * spec.scale > abs(after.fit.values[name]):
            poorly[name] = "95 % interval includes 0"
        if name in poorly and with_held:
            poorly[name] += _held_share(after, name)
    if not use_lift:
        for name in (after.fit.names if with_held else CURRENT_ONLY_WEAK):
            if name in after.fit.names and name not in poorly and name not in skip:
                se = se_of.get(name, 0.0)
                if se > CURRENT_ONLY_SE:
                    poorly[name] = (f"current only: standard error {100 * se:.0f} %"
                                    + (_held_share(after, name) if with_held else ""))
    return poorly


def _held_share(after: ModelState, name: str) -> str:
    data = after.fit.se_data.get(name)
    return (f" with the held parameters' share (held-out current {after.diagnosis.current_ratio:.2g}x"
            f" its noise: the model is not exact); {100 * data:.2g} % from the data alone"
            if data is not None else "")


#: Parameters whose only measurement is the lift record (the stroke: the lift plateau,
#: :mod:`.initial`); without it they start from the preset's prior and nothing else in the
#: data measures them directly. Their standard errors cannot say so: they assume the model
#: is right. On a foreign injector's current-only copy (benchmark, current only #0) the
#: stroke's was 0.3 % from the data alone (6 % with the held parameters) and the value
#: +108 % off. A profile check (the stroke moved x0.5 / x1.4, the rest refitted, judged on
#: held-out data) was tried and dropped: the refits stopped in other bounce-pattern minima
#: (training SSE/n 36-780 against 1.7) and their held-out verdict said nothing.
MEASURED_BY_LIFT_ONLY = ("mechanics.stroke_m",)


def lift_only_parameters(after: ModelState, use_lift: bool) -> dict[str, str]:
    """Without lift: the fitted parameters of :data:`MEASURED_BY_LIFT_ONLY`, name -> why."""
    if use_lift:
        return {}
    named = {}
    for name in MEASURED_BY_LIFT_ONLY:
        if name in after.fit.names and not after.space.specs[name].source.startswith("data"):
            spec = after.space.specs[name]
            se = after.fit.se_rel.get(name)
            named[name] = (f"current only: no lift recorded, the only measurement of it; fitted "
                           f"{after.fit.values[name]:.4g} {spec.unit} from the prior {spec.prior:.4g}"
                           f" through the model alone (its standard error"
                           f"{f' {100 * se:.1f} %' if se is not None else ''} assumes the model "
                           "is right)")
    return named


def motion_only_parameters(after: ModelState, use_lift: bool) -> dict[str, str]:
    """Without lift, the fitted mechanical parameters, name -> why, where the model's error
    shows (:func:`model_error_shows`) or the model has one iron path. The current sees them
    only through the motion (the back-EMF and the inductance's change with the gap),
    computed by a magnetic model the held-out residual says is not right, or whose scale
    is free (:data:`.model.SINGLE_IRON_SCALE`) while no lift fixes the stroke: measured on
    the benchmark's current-only #4, one iron path brought the held-out current to 1.10x the
    noise with the stroke +126 %, the mass -81 % and the spring -80 % off."""
    if use_lift:
        return {}
    if model_error_shows(after, use_lift):
        why = (f"current only, held-out current {after.diagnosis.current_ratio:.2g}x its noise "
               "(the model is not exact): seen only through the motion's imprint on the "
               "current, i.e. through the magnetic model, whose error it takes up")
    elif after.space.iron == "single":
        why = ("current only with one iron path: seen only through the motion's imprint on "
               "the current, whose amplitude neither a lift record nor the magnetic circuit's "
               "scale fixes")
    else:
        return {}
    named = {}
    for name in after.fit.names:
        if after.space.specs[name].group == "mechanical":
            se = after.fit.se_data.get(name, after.fit.se_rel.get(name))
            named[name] = why + (f"; its standard error from the data alone ({100 * se:.2g} %) "
                                 "assumes the model is right" if se is not None else "")
    return named


def scale_free_parameters(state: ModelState) -> dict[str, str]:
    """With one iron path, the fitted parameters of :data:`.model.SINGLE_IRON_SCALE`, name ->
    why (only N^2 A_gap, N A_core and N (mu_r - 1) are fixed by the data)."""
    if state.space.iron != "single":
        return {}
    why = ("one iron path: the turns and the areas scale out together (N s, A_gap / s^2, "
           "A_core / s, (mu_r - 1) / s give the same current, flux linkage and force); only "
           "N^2 A_gap, N A_core and N (mu_r - 1) are fixed: no interval")
    return {name: why for name in SINGLE_IRON_SCALE if name in state.fit.names}


def unexplained_reason(d: Diagnosis, added: Sequence[str],
                       partial: CandidateResult | None = None) -> str:
    """'' when the held-out residual is white and no candidate explained part of it, else why
    the model leaves it unexplained (with the best ``partial`` candidate: a candidate that
    passes the held-out tests shows the residual is not noise, even when it looks white)."""
    if not d.structured and partial is None:
        return ""
    level = (f"held-out residual {d.current_ratio:.2g}x (current)"
             + (f", {d.lift_ratio:.2g}x (lift)" if d.lift_ratio is not None else "")
             + " its noise level")
    beyond = f" beyond {', '.join(added)}" if added else ""
    if partial is not None:
        return (f"{level}; no candidate of the library explains it{beyond}: the best partial "
                f"one, {partial.name}, {partial.reason}")
    return f"{level} and not white; no candidate of the library explains it{beyond}"


def with_considered(state: ModelState, data: LoopData) -> None:
    """The state's intervals with the uncertainty of its held parameters (:func:`.fit.consider`)."""
    if not state.fit.considered:
        state.fit = consider(data.objective(state.space), state.fit)


def interval_note(f: FitResult) -> str:
    """What the reported intervals are (the method, the held parameters considered)."""
    if not f.interval_method:
        return ""
    held = (f"; considered: {', '.join(f.considered)}" if f.considered else "")
    return f"{f.interval_method}{held}"


def report(data: LoopData, base: BaseStage, search: Search, notes: list[str],
           t_start: float) -> IdentifyResult:
    """The result of the loop (identifiability, unexplained residual, where it showed)."""
    before, after = search.before, search.current
    for state in (before, after):
        with_considered(state, data)
        for name in scale_free_parameters(state):
            # an interval along a scale the data do not see says nothing
            state.fit.ci95.pop(name, None)
            state.fit.se_rel.pop(name, None)
    note = interval_note(after.fit)
    if note:
        notes = notes + [note]
    not_identified = dict(base.not_identified) | scale_free_parameters(after)
    for name, side in base.on_bound.items():
        if name in after.fit.names and name not in after.fit.ci95:
            not_identified[name] = f"on its {side} bound after widening the box (no interval)"
    # the stroke: the lift-only reason, the more specific of the two
    for name, why in (motion_only_parameters(after, data.use_lift)
                      | lift_only_parameters(after, data.use_lift)).items():
        not_identified.setdefault(name, why)
    # each parameter named once, with the more specific reason (not identified)
    poorly = {n: why for n, why in poorly_identified(after, data.use_lift, not_identified).items()
              if n not in not_identified}
    for se, combo in weak_directions(after.fit.jac, after.fit.names):
        what = " + ".join(f"{w:+.2f} {n}" for n, w in combo.items())
        notes = notes + [f"not identifiable from these data: the combination {what} "
                         f"(standard error {se:.3g} in natural units from noise alone)"]
        for name in (n for n in combo if n not in not_identified):
            poorly.setdefault(name, "part of a combination the data cannot fix "
                                    "(Jacobian singular value)")
    partial = best_partial([c for c in search.candidates if c.round == search.round_no])
    reason = unexplained_reason(after.diagnosis, search.added, partial)
    where = None
    if before.diagnosis.dominant_phase:
        where = compare_in_phase(data.val_setups, before.val_residual.predictions,
                                 after.val_residual.predictions, before.diagnosis.dominant_phase,
                                 data.weights, data.val_masks)
    return IdentifyResult(
        files=data.files, validation=data.validation, weights=data.weights,
        setups_train=data.train_setups, setups_val=data.val_setups, masks_train=data.train_masks,
        masks_val=data.val_masks, before=before, after=after, added_effects=list(search.added),
        candidates=search.candidates, not_identified=not_identified, poorly_identified=poorly,
        unexplained=bool(reason), unexplained_reason=reason, notes=notes,
        wall_s=time.perf_counter() - t_start, stop_reason=search.stop_reason,
        where_it_showed=where, base_fit=base.starts,
        partial_candidate=partial.name if partial is not None else None)


# --------------------------------------------------------------------------- the loop


def identify(files: Sequence[str | Path], validate: Sequence[str | Path] = (),
             options: IdentifyOptions = IdentifyOptions(), console=None) -> IdentifyResult:
    """Run the loop on measurement files (see the module docstring): prepare the data,
    initialise from it, fit the paper's model, search the effects, report."""
    t_start = time.perf_counter()
    t_ref = make_space(options.preset, options.prior, options.free).base.coil.t_ref_C
    data = prepare(files, validate, options, t_ref)
    space, init_notes = initialise_space(data, options)
    with Progress(options.progress, console) as progress:
        base = fit_paper_model(space, data, options, progress)
        search = search_effects(base, data, options, progress)
    return report(data, base, search, data.notes + init_notes + base.notes, t_start)
