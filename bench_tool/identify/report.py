"""Report of an identification: Markdown, residual plots (PNG) and the JSON result.

``write_report(result, out_dir)`` writes ``report.md``, ``result.json``,
``residuals_before.png``, ``residuals_after.png``, ``traces.png`` and
``autocorrelation.png`` into ``out_dir``. Plots use matplotlib's Agg
backend (no display needed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .diagnose import PHASE_TITLES, PHASES, phase_labels
from .pipeline import IdentifyResult, ModelState

PHASE_COLOURS = {"rise": "#dbe9f6", "travel": "#fde0c5", "impact_bounce": "#f9c0c0",
                 "hold": "#e2f0d9", "release": "#e8dcf2", "fall": "#f2f2f2"}
MAX_PLOTTED_EVENTS = 3


def _fmt(v, digits: int = 4, scale: float = 1.0, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v * scale:.{digits}g}{(' ' + unit) if unit else ''}"


def metrics_rows(d: dict) -> list[tuple[str, str, str]]:
    """(metric, before, after) rows from a result dict."""
    b, a = d["before"], d["after"]

    def row(label, key, scale=1.0, unit="", digits=4):
        return (label, _fmt(b.get(key), digits, scale, unit), _fmt(a.get(key), digits, scale, unit))

    return [
        row("current NRMSE", "current_nrmse"),
        row("current FIT", "fit_pct", unit="%"),
        row("current RMS error", "current_rms_A", 1e3, "mA"),
        row("lift RMS error", "lift_rms_m", 1e6, "µm"),
        row("opening time error (mean abs)", "opening_time_error_s", 1e6, "µs"),
        row("closing time error (mean abs)", "closing_time_error_s", 1e6, "µs"),
        row("bouncing energy error (mean abs)", "bouncing_energy_error"),
        row("bouncing energy error (relative)", "bouncing_energy_rel_error", 100, "%", 3),
    ]


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _diag_section(title: str, diag: dict) -> str:
    lines = [f"### {title}", ""]
    lines += [f"- {s}" for s in diag.get("summary", [])]
    lines.append("")
    rows = []
    for p in diag["phases"]:
        if not p["n"]:
            continue
        rows.append([PHASE_TITLES[p["phase"]], str(p["n"]), _fmt(p["current_rms_A"], 3, 1e3, "mA"),
                     _fmt(p["current_ratio"], 3), _fmt(p["lift_rms_m"], 3, 1e6, "µm"),
                     _fmt(p["lift_ratio"], 3), f"{100 * p['sse_share']:.0f} %"])
    lines.append(_table(["phase", "samples", "current RMS", "x noise", "lift RMS", "x noise",
                         "share of SSE"], rows))
    lines.append("")
    corr_rows = []
    for ch, corr in diag.get("correlations", {}).items():
        items = sorted(((k, v) for k, v in corr.items() if v is not None),
                       key=lambda kv: -abs(kv[1]))[:5]
        corr_rows.append([ch, ", ".join(f"{k} {v:+.2f}" for k, v in items)])
    if corr_rows:
        lines.append("Correlation of the residual with model states, derivatives and the "
                     "operating point (Pearson r, largest first):")
        lines.append("")
        lines.append(_table(["channel", "regressors"], corr_rows))
        lines.append("")
    lb = diag.get("ljung_box_p_median", {})
    lag1 = diag.get("lag1_autocorrelation", {})
    lines.append("Whiteness: " + "; ".join(
        f"{ch}: Ljung-Box median p = {_fmt(lb.get(ch), 2)}, lag-1 autocorrelation "
        f"{_fmt(lag1.get(ch), 2)}" for ch in lb if lb.get(ch) is not None)
        + f" → {'white' if diag.get('white') else 'not white'}.")
    scores = diag.get("candidate_scores") or {}
    if scores:
        lines.append("")
        lines.append("Score test (linearised share of the training SSE each candidate would "
                     "remove): " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in
                                             sorted(scores.items(), key=lambda kv: -kv[1])))
    lines.append("")
    return "\n".join(lines)


def markdown(result: IdentifyResult, d: dict, images: dict[str, str]) -> str:
    """The Markdown report."""
    val = d["validation"]
    lines = ["# Identification report", ""]
    lines.append(f"Input: {', '.join(Path(f).name for f in d['files'])} — "
                 f"{len(result.setups_train)} training event(s), held-out: "
                 f"{', '.join(val['events'])} ({val['mode']}).")
    lines.append(f"Model: {d['model']}. Noise level estimated from the data: current "
                 f"{_fmt(d['noise']['current_A'], 3, 1e3, 'mA')}, lift "
                 f"{_fmt(d['noise']['lift_m'], 3, 1e6, 'µm')}.")
    lines.append("")
    lines.append("## Before and after (held-out data)")
    lines.append("")
    lines.append("'Before' is the paper's model (no extra effects) fitted by least squares; "
                 "'after' adds the effects below.")
    lines.append("")
    lines.append(_table(["metric", "before", "after"], [list(r) for r in metrics_rows(d)]))
    lines.append("")
    w = d.get("where_it_showed")
    if w:
        lines.append(f"Where the paper's model missed most (its held-out residual is densest in "
                     f"the {PHASE_TITLES[w['phase']]} phase), on the same samples:")
        lines.append("")
        rows = [["current RMS", _fmt(w["current_rms_before_A"], 3, 1e3, "mA"),
                 _fmt(w["current_rms_after_A"], 3, 1e3, "mA"),
                 _fmt(w["noise_current_A"], 3, 1e3, "mA")]]
        if w.get("lift_rms_before_m") is not None:
            rows.append(["lift RMS", _fmt(w["lift_rms_before_m"], 3, 1e6, "µm"),
                         _fmt(w["lift_rms_after_m"], 3, 1e6, "µm"),
                         _fmt(w["noise_lift_m"], 3, 1e6, "µm")])
            rows.append(["lift RMS above the noise", _fmt(w["lift_excess_before"], 3, 1e6, "µm"),
                         _fmt(w["lift_excess_after"], 3, 1e6, "µm"), ""])
        lines.append(_table(["metric", "before", "after", "noise level"], rows))
        lines.append("")
    if d.get("before_train") and d.get("after_train"):
        lines.append("On the fitted (training) data, for comparison:")
        lines.append("")
        lines.append(_table(["metric", "before", "after"], [list(r) for r in metrics_rows(
            {"before": d["before_train"], "after": d["after_train"]})]))
        lines.append("")
    if val["mode"] == "time-split":
        lines.append("Opening and closing times and bouncing energies need the whole record and "
                     "are measured on all of it (with a time split they lie in the fitted part).")
        lines.append("")
    lines.append("## Effects added")
    lines.append("")
    if d["effects"]:
        lines.append(_table(["effect", "strength", "95 % interval", "unit", "what it is"], [
            [e["name"], _fmt(e["strength"]), f"{_fmt(e['ci95'][0])} … {_fmt(e['ci95'][1])}",
             e["unit"], e["summary"]] for e in d["effects"]]))
    else:
        lines.append("None.")
    lines.append("")
    lines.append(f"Stop: {d['stop_reason']}.")
    lines.append("")
    if d["unexplained"]:
        lines.append(f"**Unexplained residual**: {d['unexplained_reason']}.")
    else:
        lines.append("No clear residual structure is left unexplained.")
    lines.append("")
    lines.append("## Candidates tested")
    lines.append("")
    lines.append("Each candidate: its strength and every baseline parameter refitted on the "
                 "training events; judged on the held-out events. Added only with held-out "
                 "SSE lower by the required margin, significant against the noise, BIC lower, and "
                 "most of the held-out misfit above the noise removed (a candidate that passes "
                 "all but the last explains only part of the misfit).")
    lines.append("")
    rows = []
    for c in d["candidates"]:
        rows.append([str(c["round"]), c["name"], f"{_fmt(c['strength'])} {c['unit']}",
                     f"{100 * (c['score'] or 0):.1f} %", f"{-100 * c['val_gain']:+.1f} %"
                     if c["val_gain"] is not None else "n/a", _fmt(c["noise_p"], 2),
                     _fmt(c["dm_p"], 2), _fmt(c["delta_bic"], 4),
                     f"{100 * c['misfit_share']:.0f} %" if c.get("misfit_share") is not None
                     else "n/a", "yes" if c["accepted"] else "no", c["reason"]])
    lines.append(_table(["round", "candidate", "strength", "score", "held-out SSE",
                         "noise p", "DM p", "ΔBIC", "misfit removed", "passes", "reason"], rows)
                 if rows else "None tested.")
    lines.append("")
    lines.append("## Residual diagnosis")
    lines.append("")
    lines.append(_diag_section("Before (paper's model), held-out data", d["diagnosis_before"]))
    lines.append(_diag_section("After, held-out data", d["diagnosis_after"]))
    if d.get("diagnosis_before_train"):
        lines.append(_diag_section("Before (paper's model), fitted data",
                                   d["diagnosis_before_train"]))
    if d.get("diagnosis_after_train"):
        lines.append(_diag_section("After, fitted data", d["diagnosis_after_train"]))
    for key, title in (("traces", "Measured and modelled traces (held-out events)"),
                       ("before", "Residuals before"), ("after", "Residuals after"),
                       ("acf", "Residual autocorrelation")):
        if key in images:
            lines.append(f"![{title}]({images[key]})")
            lines.append("")
    lines.append("## Parameters")
    lines.append("")
    rows = []
    for name, p in d["parameters"].items():
        ci = p.get("ci95")
        before = d["parameters_before"].get(name, {}).get("value")
        rows.append([name, _fmt(p["value"], 5), f"{_fmt(ci[0], 4)} … {_fmt(ci[1], 4)}" if ci else
                     "held", _fmt(before, 5), _fmt(p["prior"], 5), p["unit"], p["source"]])
    lines.append(_table(["parameter", "after", "95 % interval", "before", "prior", "unit",
                         "source of the prior"], rows))
    lines.append("")
    if d["not_identified"] or d["poorly_identified"]:
        lines.append("### What these data cannot identify")
        lines.append("")
        for name, why in d["not_identified"].items():
            lines.append(f"- `{name}`: {why}")
        for name, why in d["poorly_identified"].items():
            lines.append(f"- `{name}` (poorly): {why}")
        lines.append("")
    if d["notes"]:
        lines.append("## Notes and assumptions")
        lines.append("")
        lines += [f"- {n}" for n in d["notes"]]
        lines.append("")
    fb, fa = d["fit"]["before"], d["fit"]["after"]
    lines.append(f"Fit: before {fb['nfev']} evaluations / {fb['njev']} Jacobians "
                 f"({fb['wall_s']:.1f} s), after {fa['nfev']} / {fa['njev']} ({fa['wall_s']:.1f} s); "
                 f"whole run {d['wall_s']:.1f} s. "
                 f"{fa.get('interval_method') or 'Confidence intervals from the Jacobian.'}")
    lines.append("")
    return "\n".join(lines)


def _shade(ax, t_ms: np.ndarray, labels: np.ndarray) -> None:
    if t_ms.size == 0:
        return
    start = 0
    for j in range(1, t_ms.size + 1):
        if j == t_ms.size or labels[j] != labels[start]:
            ax.axvspan(t_ms[start], t_ms[min(j, t_ms.size - 1)],
                       color=PHASE_COLOURS[PHASES[labels[start]]], lw=0, zorder=0)
            start = j


def plot_residuals(result: IdentifyResult, state: ModelState, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    setups = result.setups_val[:MAX_PLOTTED_EVENTS]
    masks = result.masks_val[:MAX_PLOTTED_EVENTS]
    preds = state.val_residual.predictions
    has_lift = any(s.has_lift for s in setups)
    rows = 2 if has_lift else 1
    fig, axes = plt.subplots(rows, len(setups), figsize=(4.5 * len(setups), 2.8 * rows),
                             squeeze=False, sharex="col")
    for k, (s, p, m) in enumerate(zip(setups, preds, masks, strict=False)):
        lab = phase_labels(s, p)
        t = s.t_s * 1e3
        ax = axes[0][k]
        _shade(ax, t, lab)
        ax.plot(t[m], (p.i_A[m] - s.i_A[m]) * 1e3, lw=0.6, color="C0")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"{s.label}", fontsize=8)
        ax.set_ylabel("current residual [mA]") if k == 0 else None
        if has_lift:
            ax = axes[1][k]
            _shade(ax, t, lab)
            if s.has_lift:
                lm = m & s.lift_mask
                ax.plot(t[lm], (p.lift_m[lm] - s.lift_m[lm]) * 1e6, lw=0.6, color="C3")
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylabel("lift residual [µm]") if k == 0 else None
        axes[-1][k].set_xlabel("time [ms]")
    handles = [Patch(color=PHASE_COLOURS[p], label=PHASE_TITLES[p]) for p in PHASES]
    fig.legend(handles=handles, loc="lower center", ncol=6 if len(setups) > 1 else 3, fontsize=7,
               frameon=False)
    fig.suptitle(title + " (model − measurement, held-out events)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06 if len(setups) > 1 else 0.1, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_traces(result: IdentifyResult, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    setups = result.setups_val[:MAX_PLOTTED_EVENTS]
    pb = result.before.val_residual.predictions
    pa = result.after.val_residual.predictions
    has_lift = any(s.has_lift for s in setups)
    rows = 2 if has_lift else 1
    fig, axes = plt.subplots(rows, len(setups), figsize=(4.5 * len(setups), 2.8 * rows),
                             squeeze=False, sharex="col")
    for k, s in enumerate(setups):
        t = s.t_s * 1e3
        ax = axes[0][k]
        ax.plot(t, s.i_A, lw=0.8, color="0.5", label="measured")
        ax.plot(t, pb[k].i_A, lw=0.8, color="C1", label="before")
        ax.plot(t, pa[k].i_A, lw=0.8, ls="--", color="C0", label="after")
        ax.set_title(s.label, fontsize=8)
        ax.set_ylabel("current [A]") if k == 0 else None
        if has_lift:
            ax = axes[1][k]
            if s.has_lift:
                ax.plot(t, s.lift_m * 1e3, lw=0.8, color="0.5")
            ax.plot(t, pb[k].lift_m * 1e3, lw=0.8, color="C1")
            ax.plot(t, pa[k].lift_m * 1e3, lw=0.8, ls="--", color="C0")
            ax.set_ylabel("lift [mm]") if k == 0 else None
        axes[-1][k].set_xlabel("time [ms]")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_acf(result: IdentifyResult, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3), squeeze=False)
    for k, (state, name) in enumerate(((result.before, "before"), (result.after, "after"))):
        ax = axes[0][k]
        for ch, colour in (("current", "C0"), ("lift", "C3")):
            acf = state.diagnosis.acf.get(ch)
            if acf:
                ax.plot(np.arange(1, len(acf) + 1), acf, marker=".", lw=0.8, color=colour, label=ch)
        n = np.mean([s.t_s.size for s in result.setups_val])
        ax.axhline(1.96 / math.sqrt(max(n, 1)), color="k", lw=0.5, ls=":")
        ax.axhline(-1.96 / math.sqrt(max(n, 1)), color="k", lw=0.5, ls=":")
        ax.set_title(f"residual autocorrelation, {name}", fontsize=9)
        ax.set_xlabel("lag [samples]")
        ax.set_ylim(-0.3, 1.0)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(result: IdentifyResult, out_dir: str | Path, d: dict | None = None) -> Path:
    """Write the report files; returns the path of report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = d if d is not None else result.to_dict()
    images = {"traces": "traces.png", "before": "residuals_before.png",
              "after": "residuals_after.png", "acf": "autocorrelation.png"}
    plot_traces(result, out / images["traces"])
    plot_residuals(result, result.before, out / images["before"], "Residuals before")
    plot_residuals(result, result.after, out / images["after"], "Residuals after")
    plot_acf(result, out / images["acf"])
    (out / "result.json").write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
    md = out / "report.md"
    md.write_text(markdown(result, d, images), encoding="utf-8")
    return md
