"""Residual diagnosis: where the residual sits, what it follows, whether it is white.

- Phases (from the *model's* needle states, so they exist without a lift
  sensor): current rise (switch-on until the needle moves), travel (to the
  first impact at the pole), impact and bounce (first to last impact, at the
  pole and at the seat), hold (resting at the pole until switch-off),
  release (switch-off until the needle leaves the pole), fall (the flight to
  the seat and the rest after the closing bounces).
- Correlation of the current and lift residuals with the model's states and
  their derivatives (current, di/dt, flux, dPhi/dt, lift, velocity, |v|,
  coil voltage) and with the operating point (supply, coil temperature, gas
  pressure).
- Whiteness: Ljung-Box test per event and channel, lag-1 autocorrelation.
- Score (Lagrange-multiplier) test of every candidate effect: the share of
  the residual's sum of squares that a small amount of the effect would
  remove once the baseline parameters have re-adjusted (linearised; the full
  fits in :mod:`.candidates` decide).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .evaluate import Prediction, sample_trace
from .events import EventSetup
from .fit import Residual, Weights
from .metrics import autocorrelation, ljung_box, rms

PHASES = ("rise", "travel", "impact_bounce", "hold", "release", "fall")
PHASE_TITLES = {"rise": "current rise", "travel": "travel", "impact_bounce": "impact and bounce",
                "hold": "hold", "release": "release", "fall": "fall"}
REGRESSORS = ("i", "di_dt", "flux", "dflux_dt", "lift", "velocity", "abs_velocity", "u_coil",
              "u_supply", "coil_temp", "p_gas")
#: A residual this many times its noise level (RMS) counts as structure.
STRUCTURE_RATIO = 1.5


def phase_labels(setup: EventSetup, pred: Prediction) -> np.ndarray:
    """Phase index (into PHASES) of every measured sample, from the model trace."""
    tr = pred.trace
    t = setup.t_s
    stroke = tr.stroke_m
    t_off = setup.t_off_s if setup.switch_off else math.inf
    moving = np.nonzero(tr.lift_m > 0)[0]
    t_move = float(tr.t_s[moving[0]]) if moving.size else math.inf
    pole = [im.t_s for im in tr.impacts if im.stop == "pole" and im.t_s < t_off]
    seat = [im.t_s for im in tr.impacts if im.stop == "seat" and im.t_s >= t_off]
    t_pole1 = pole[0] if pole else math.inf
    t_pole_last = pole[-1] if pole else math.inf
    leave = np.nonzero((tr.t_s >= t_off) & (tr.lift_m < stroke * (1 - 1e-6)))[0] if pole else []
    t_leave = float(tr.t_s[leave[0]]) if len(leave) else t_off
    t_seat1 = seat[0] if seat else math.inf
    t_seat_last = seat[-1] if seat else math.inf
    lab = np.full(t.size, PHASES.index("fall"))
    on = t < t_off
    lab[on & (t < t_move)] = PHASES.index("rise")
    lab[on & (t >= t_move) & (t < t_pole1)] = PHASES.index("travel")
    lab[on & (t >= t_pole1) & (t <= t_pole_last)] = PHASES.index("impact_bounce")
    lab[on & (t > t_pole_last)] = PHASES.index("hold")
    off = ~on
    lab[off & (t < t_leave)] = PHASES.index("release")
    lab[off & (t >= t_seat1) & (t <= t_seat_last)] = PHASES.index("impact_bounce")
    return lab


@dataclass
class PhaseStats:
    phase: str
    n: int
    current_rms_A: float
    lift_rms_m: float | None
    current_ratio: float          #: RMS / noise level
    lift_ratio: float | None
    sse_share: float              #: share of the normalised SSE


@dataclass
class Diagnosis:
    """What the residual of one model looks like on a set of events."""

    phases: list[PhaseStats]
    correlations: dict[str, dict[str, float]]      #: channel -> regressor -> Pearson r
    ljung_box_p: dict[str, list[float]]            #: channel -> p per event
    lag1: dict[str, float]                         #: channel -> pooled lag-1 autocorrelation
    acf: dict[str, list[float]]                    #: channel -> pooled ACF, lags 1..50
    current_ratio: float                           #: residual RMS / noise, current
    lift_ratio: float | None
    white: bool
    structured: bool
    dominant_phase: str
    scores: dict[str, float] = field(default_factory=dict)   #: candidate -> share of SSE (linearised)
    summary: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "phases": [p.__dict__ for p in self.phases],
            "correlations": self.correlations,
            "ljung_box_p_median": {k: (float(np.median(v)) if v else None)
                                   for k, v in self.ljung_box_p.items()},
            "lag1_autocorrelation": self.lag1,
            "current_rms_over_noise": self.current_ratio,
            "lift_rms_over_noise": self.lift_ratio,
            "white": self.white, "structured": self.structured,
            "dominant_phase": self.dominant_phase, "candidate_scores": self.scores,
            "summary": self.summary,
        }


def _regressors(setup: EventSetup, pred: Prediction) -> dict[str, np.ndarray]:
    tr = pred.trace
    dt = 1.0 / setup.sim_rate_hz
    col = {
        "i": tr.i_coil_A, "di_dt": np.gradient(tr.i_coil_A, dt), "flux": tr.flux_Wb,
        "dflux_dt": np.gradient(tr.flux_Wb, dt), "lift": tr.lift_m, "velocity": tr.velocity_m_s,
        "abs_velocity": np.abs(tr.velocity_m_s), "u_coil": tr.u_coil_V,
    }
    out = {k: sample_trace(tr, setup, v) for k, v in col.items()}
    n = setup.t_s.size
    out["u_supply"] = np.full(n, setup.op.u_supply_V)
    out["coil_temp"] = np.full(n, setup.op.coil_temp_C)
    out["p_gas"] = np.full(n, setup.op.p_gas_bar)
    return out


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.size < 3:
        return math.nan
    sa, sb = a.std(), b.std()
    if sa <= 0 or sb <= 0:
        return math.nan
    return float(np.mean((a - a.mean()) * (b - b.mean())) / (sa * sb))


def diagnose(setups: Sequence[EventSetup], residual: Residual, weights: Weights,
             masks: Sequence[np.ndarray] | None = None) -> Diagnosis:
    """Diagnose a residual (from :class:`.fit.Objective`) on its events."""
    masks = list(masks) if masks is not None else [np.ones(s.t_s.size, bool) for s in setups]
    preds = residual.predictions
    labels_c, labels_x, regs_c, regs_x = [], [], [], []
    for s, p, m in zip(setups, preds, masks, strict=False):
        lab = phase_labels(s, p)
        reg = _regressors(s, p)
        labels_c.append(lab[m])
        regs_c.append({k: v[m] for k, v in reg.items()})
        lm = m & s.lift_mask
        labels_x.append(lab[lm])
        regs_x.append({k: v[lm] for k, v in reg.items()})
    rc = np.concatenate(residual.current) if residual.current else np.zeros(0)
    rx = np.concatenate(residual.lift) if residual.lift else np.zeros(0)
    lc = np.concatenate(labels_c) if labels_c else np.zeros(0, int)
    lx = np.concatenate(labels_x) if labels_x else np.zeros(0, int)
    has_lift = rx.size > 0
    total = float(rc @ rc + rx @ rx) or 1.0
    phases = []
    for k, name in enumerate(PHASES):
        c, x = rc[lc == k], rx[lx == k]
        phases.append(PhaseStats(
            phase=name, n=int(c.size),
            current_rms_A=rms(c) * weights.sigma_i_A if c.size else math.nan,
            lift_rms_m=(rms(x) * weights.sigma_x_m if x.size else math.nan) if has_lift else None,
            current_ratio=rms(c) if c.size else math.nan,
            lift_ratio=(rms(x) if x.size else math.nan) if has_lift else None,
            sse_share=float(c @ c + x @ x) / total))
    # where it sits: the phase with the densest misfit (mean squared normalised residual)
    dense = [(float(np.mean(np.concatenate([rc[lc == k] ** 2, rx[lx == k] ** 2]))), name)
             for k, name in enumerate(PHASES) if np.count_nonzero(lc == k) >= 5]
    dominant = max(dense)[1] if dense else ""
    correlations: dict[str, dict[str, float]] = {"current": {}, "lift": {}}
    for name in REGRESSORS:
        a = np.concatenate([r[name] for r in regs_c]) if regs_c else np.zeros(0)
        correlations["current"][name] = _corr(rc, a)
        if has_lift:
            b = np.concatenate([r[name] for r in regs_x])
            correlations["lift"][name] = _corr(rx, b)
    if not has_lift:
        correlations.pop("lift")
    lb: dict[str, list[float]] = {"current": [], "lift": []}
    for seg in residual.current:
        if seg.size > 30:
            lb["current"].append(ljung_box(seg, 20)[1])
    for seg in residual.lift:
        if seg.size > 30:
            lb["lift"].append(ljung_box(seg, 20)[1])
    lag1, acf = {}, {}
    for ch, segs in (("current", residual.current), ("lift", residual.lift)):
        segs = [s for s in segs if s.size > 60]
        if not segs:
            continue
        rhos = np.array([autocorrelation(s, 50) for s in segs if autocorrelation(s, 50).size == 50])
        if rhos.size:
            mean = rhos.mean(axis=0)
            acf[ch] = [float(v) for v in mean]
            lag1[ch] = float(mean[0])
    ratio_c = rms(rc)
    ratio_x = rms(rx) if has_lift else None
    rejected = [p < 0.01 for ps in lb.values() for p in ps]
    white = not rejected or (sum(rejected) <= len(rejected) / 2)
    above = ratio_c > STRUCTURE_RATIO or (ratio_x is not None and ratio_x > STRUCTURE_RATIO)
    structured = bool(above and not white)
    diag = Diagnosis(phases=phases, correlations=correlations, ljung_box_p=lb, lag1=lag1, acf=acf,
                     current_ratio=ratio_c, lift_ratio=ratio_x, white=white, structured=structured,
                     dominant_phase=dominant)
    diag.summary = summarise(diag)
    return diag


@dataclass
class PhaseComparison:
    """Held-out error in one phase of the event, before and after, on the SAME
    samples (the phase as the ``before`` model places it). An effect that acts
    in one phase only (e.g. a speed-dependent restitution on the bounces) is
    judged here: over the whole record its signature is diluted by the samples
    where it cannot act. Errors are RMS in A / m; ``noise_*`` the noise level."""

    phase: str
    n_current: int
    n_lift: int
    current_rms_before_A: float
    current_rms_after_A: float
    lift_rms_before_m: float | None
    lift_rms_after_m: float | None
    noise_current_A: float
    noise_lift_m: float

    def excess(self, channel: str, which: str) -> float | None:
        """RMS error above the noise, sqrt(max(rms^2 - noise^2, 0)), of
        ``channel`` ("current"/"lift") for ``which`` ("before"/"after")."""
        unit, noise = (("A", self.noise_current_A) if channel == "current"
                       else ("m", self.noise_lift_m))
        v = getattr(self, f"{channel}_rms_{which}_{unit}")
        if v is None or not math.isfinite(v):
            return None
        return math.sqrt(max(v * v - noise * noise, 0.0))

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        for ch in ("current", "lift"):
            for w in ("before", "after"):
                d[f"{ch}_excess_{w}"] = self.excess(ch, w)
        return d


def compare_in_phase(setups: Sequence[EventSetup], before: Sequence[Prediction],
                     after: Sequence[Prediction], phase: str, weights: Weights,
                     masks: Sequence[np.ndarray] | None = None) -> PhaseComparison:
    """Errors of two models' predictions in ``phase`` (labelled from ``before``)."""
    masks = list(masks) if masks is not None else [np.ones(s.t_s.size, bool) for s in setups]
    k = PHASES.index(phase)
    eb_c, ea_c, eb_x, ea_x = [], [], [], []
    for s, pb, pa, m in zip(setups, before, after, masks, strict=False):
        sel = m & (phase_labels(s, pb) == k)
        eb_c.append(pb.i_A[sel] - s.i_A[sel])
        ea_c.append(pa.i_A[sel] - s.i_A[sel])
        if s.has_lift:
            sx = sel & s.lift_mask
            eb_x.append(pb.lift_m[sx] - s.lift_m[sx])
            ea_x.append(pa.lift_m[sx] - s.lift_m[sx])
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0))
    cb, ca, xb, xa = cat(eb_c), cat(ea_c), cat(eb_x), cat(ea_x)
    return PhaseComparison(
        phase=phase, n_current=int(cb.size), n_lift=int(xb.size),
        current_rms_before_A=rms(cb) if cb.size else math.nan,
        current_rms_after_A=rms(ca) if ca.size else math.nan,
        lift_rms_before_m=rms(xb) if xb.size else None,
        lift_rms_after_m=rms(xa) if xa.size else None,
        noise_current_A=weights.sigma_i_A, noise_lift_m=weights.sigma_x_m)


def summarise(d: Diagnosis) -> list[str]:
    """A few sentences an engineer reads first."""
    out = []
    lvl = f"current residual {d.current_ratio:.2g}x its noise level"
    if d.lift_ratio is not None:
        lvl += f", lift residual {d.lift_ratio:.2g}x"
    out.append(lvl + ("; white" if d.white else "; not white (Ljung-Box)"))
    ranked = sorted((p for p in d.phases if p.n), key=lambda p: -p.sse_share)
    if ranked:
        out.append("largest share of the misfit: " + ", ".join(
            f"{PHASE_TITLES[p.phase]} {100 * p.sse_share:.0f} %" for p in ranked[:3]))
    for ch, corr in d.correlations.items():
        good = [(abs(v), k, v) for k, v in corr.items() if np.isfinite(v)]
        good.sort(reverse=True)
        if good and good[0][0] > 0.2:
            out.append(f"{ch} residual follows " + ", ".join(f"{k} (r = {v:+.2f})"
                                                             for _, k, v in good[:3]))
    return out


def score_tests(J_base: np.ndarray, r: np.ndarray, columns: dict[str, np.ndarray]) -> dict[str, float]:
    """Share of ||r||^2 that each candidate column would remove after projecting out J_base.

    A candidate whose Gauss-Newton step would be negative (the effect would
    have to act backwards) scores 0.
    """
    sse = float(r @ r) or 1.0
    out = {}
    if J_base.size:
        q, _ = np.linalg.qr(J_base)
    for name, col in columns.items():
        c = col - q @ (q.T @ col) if J_base.size else col
        cc = float(c @ c)
        if cc <= 0 or not np.isfinite(cc):
            out[name] = 0.0
            continue
        g = float(c @ r)
        step = -g / cc
        out[name] = (g * g / cc) / sse if step > 0 else 0.0
    return out
