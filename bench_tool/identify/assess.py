"""Held-out assessment of a model: the numbers of the before/after report.

Per set of events (pooled over samples): current NRMSE and FIT [%], lift RMS
error [m], opening and closing time errors [s] (model minus measurement, the
same detector on both: first arrival within 5 % of the upper stop after
switch-on, first arrival within 5 % of the seat after switch-off), and the
bouncing energy (Eq. 15, ``ecu_emulator.plant.energy``) of the opening and
the closing, model against measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ecu_emulator.plant.energy import EnergyWindow, window_integral, window_start

from .evaluate import Prediction
from .events import EventSetup
from .metrics import closing_time, fit_pct, lift_plateau, nrmse, opening_time, rms


@dataclass
class EventAssessment:
    label: str
    current_nrmse: float
    current_rms_A: float
    lift_rms_m: float | None
    t_open_meas_s: float | None
    t_open_model_s: float | None
    t_close_meas_s: float | None
    t_close_model_s: float | None
    w_open_meas: float | None
    w_open_model: float | None
    w_close_meas: float | None
    w_close_model: float | None


@dataclass
class Assessment:
    """Pooled numbers over a set of events (``None`` where the data cannot tell)."""

    current_nrmse: float
    fit_pct: float
    current_rms_A: float
    lift_rms_m: float | None
    opening_time_error_s: float | None     #: mean |model - measured|
    closing_time_error_s: float | None
    opening_time_bias_s: float | None      #: mean (model - measured)
    closing_time_bias_s: float | None
    bouncing_energy_error: float | None    #: mean |W_model - W_measured| over both stops
    bouncing_energy_rel_error: float | None  #: the same over mean W_measured
    n_events: int
    events: list[EventAssessment] = field(default_factory=list)

    def to_dict(self, per_event: bool = False) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "events"}
        d["opening_time_error_us"] = _us(self.opening_time_error_s)
        d["closing_time_error_us"] = _us(self.closing_time_error_s)
        d["lift_rms_um"] = None if self.lift_rms_m is None else self.lift_rms_m * 1e6
        if per_event:
            d["events"] = [e.__dict__ for e in self.events]
        return _clean(d)


def _us(v: float | None) -> float | None:
    return None if v is None else v * 1e6


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating,)):
        return _clean(float(obj))
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def energy_window(t_open_s: float | None) -> EnergyWindow:
    """The plant's window, stretched for an actuator that opens later than its deadline."""
    w = EnergyWindow()
    if t_open_s is not None and t_open_s > 0.8 * w.t_deadline_open_s:
        return EnergyWindow(t_window_s=max(w.t_window_s, 0.3 * t_open_s),
                            t_deadline_open_s=1.5 * t_open_s,
                            t_deadline_close_s=max(w.t_deadline_close_s, 1.5 * t_open_s))
    return w


def paired_energies(t: np.ndarray, x_meas: np.ndarray, x_model: np.ndarray, stroke: float,
                    t_off: float, stop: str, window: EnergyWindow) -> tuple[float, float]:
    """Bouncing energy (Eq. 15, as ``ecu_emulator.plant.energy``) of measurement and model
    over one common window.

    The plant's definition opens the window at the first arrival within 2 % of
    the stop; on a noisy, sampled lift that arrival can be missed at the first
    (sharp) impact and found one bounce later, which would compare two
    different windows. Both are integrated from the earlier of the two starts.
    """
    xm = np.clip(x_meas, 0.0, stroke)
    xp = np.clip(x_model, 0.0, stroke)
    start = min(window_start(t, xm, stroke, t_off, stop, window),
                window_start(t, xp, stroke, t_off, stop, window))
    end = start + window.t_window_s
    if stop == "pole":
        end = min(end, t_off)
    end = min(end, float(t[-1]))
    out = []
    for x in (xm, xp):
        d = (stroke - x) if stop == "pole" else x
        out.append(window_integral(t, (d / stroke) ** 2, start, end) / window.t_window_s)
    return out[0], out[1]


def assess(setups: Sequence[EventSetup], preds: Sequence[Prediction],
           masks: Sequence[np.ndarray] | None = None) -> Assessment:
    """Compare model predictions with the measurement at ``setups`` (masked samples only)."""
    masks = list(masks) if masks is not None else [np.ones(s.t_s.size, bool) for s in setups]
    ys, yh, lift_err = [], [], []
    events = []
    d_open, d_close, w_err, w_meas_all = [], [], [], []
    for s, p, m in zip(setups, preds, masks, strict=False):
        ys.append(s.i_A[m])
        yh.append(p.i_A[m])
        ev = EventAssessment(s.label, nrmse(s.i_A[m], p.i_A[m]), rms(p.i_A[m] - s.i_A[m]), None,
                             None, None, None, None, None, None, None, None)
        if s.has_lift:
            lm = m & s.lift_mask
            err = p.lift_m[lm] - s.lift_m[lm]
            lift_err.append(err)
            ev.lift_rms_m = rms(err)
            # timing and energy need the whole record: use every measured sample
            sel = s.lift_mask
            t, xm, xp = s.t_s[sel], s.lift_m[sel], p.lift_m[sel]
            plateau = lift_plateau(xm)
            if plateau > 0:
                ev.t_open_meas_s = opening_time(t, xm, plateau)
                ev.t_open_model_s = opening_time(t, xp, plateau)
                if s.switch_off:
                    ev.t_close_meas_s = closing_time(t, xm, plateau, s.t_off_s)
                    ev.t_close_model_s = closing_time(t, xp, plateau, s.t_off_s)
                win = energy_window(ev.t_open_meas_s)
                t_off = s.t_off_s if s.switch_off else float(t[-1]) + 1.0
                ev.w_open_meas, ev.w_open_model = paired_energies(t, xm, xp, plateau, t_off,
                                                                  "pole", win)
                if s.switch_off:
                    ev.w_close_meas, ev.w_close_model = paired_energies(t, xm, xp, plateau, t_off,
                                                                        "seat", win)
            for a, b, acc in ((ev.t_open_model_s, ev.t_open_meas_s, d_open),
                              (ev.t_close_model_s, ev.t_close_meas_s, d_close)):
                if a is not None and b is not None:
                    acc.append(a - b)
            for a, b in ((ev.w_open_model, ev.w_open_meas), (ev.w_close_model, ev.w_close_meas)):
                if a is not None and b is not None:
                    w_err.append(abs(a - b))
                    w_meas_all.append(b)
        events.append(ev)
    y = np.concatenate(ys) if ys else np.zeros(0)
    y_hat = np.concatenate(yh) if yh else np.zeros(0)
    le = np.concatenate(lift_err) if lift_err else None
    w_mean = float(np.mean(w_meas_all)) if w_meas_all else math.nan
    return Assessment(
        current_nrmse=nrmse(y, y_hat), fit_pct=fit_pct(y, y_hat), current_rms_A=rms(y_hat - y),
        lift_rms_m=None if le is None or le.size == 0 else rms(le),
        opening_time_error_s=float(np.mean(np.abs(d_open))) if d_open else None,
        closing_time_error_s=float(np.mean(np.abs(d_close))) if d_close else None,
        opening_time_bias_s=float(np.mean(d_open)) if d_open else None,
        closing_time_bias_s=float(np.mean(d_close)) if d_close else None,
        bouncing_energy_error=float(np.mean(w_err)) if w_err else None,
        bouncing_energy_rel_error=(float(np.mean(w_err)) / w_mean
                                   if w_err and w_mean > 0 else None),
        n_events=len(setups), events=events)
