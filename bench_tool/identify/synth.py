"""Emulated bench recordings: the plant with an (undeclared) effect, plus noise.

:func:`simulate_measurement` draws operating points spread over supply
voltage, gas pressure and coil temperature (a Latin hypercube, so even a
handful of events covers the ranges), drive patterns with a few brake
variants (none, opening, closing, both), runs the truth plant and adds white
Gaussian noise to current and lift. The truth (effect, strength, parameter
spread, every event's operating point and pattern) goes to a sidecar JSON
file; the measurement file itself names no effect.

The truth injector is the default one with a manufacturing spread: each
parameter of :data:`SPREAD_PARAMETERS` is scaled by (1 + spread * N(0, 1))
(clipped at +-2.5 spread). ``truth_changes`` change any other plant
parameter or replace a B-H curve, to build effects that are not in the
library.

Drive edges are on the acquisition grid (the FPGA switches synchronously
with its 100 kHz acquisition), so the pattern can be read back exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from ecu_emulator.plant import (EFFECTS, DrivePattern, InjectorParameters, OperatingPoint,
                                default_injector, make_effect, simulate_batch)
from ecu_emulator.plant.materials import MU_0, BHCurve

from .measurement import MeasuredEvent, Measurement, write_measurement

#: Parameters that differ from injector to injector (the fit frees them all).
SPREAD_PARAMETERS = (
    "coil.r20_ohm", "mechanics.mass_kg", "mechanics.k_spring_N_per_m", "mechanics.f_preload_N",
    "mechanics.k_damping_Ns_per_m", "mechanics.k_res_upper", "mechanics.k_res_lower",
    "mechanics.stroke_m", "magnetic.g_residual_m",
)

#: Operating ranges of the emulated bench: supply [V], gas pressure [bar], coil temperature [degC].
U_RANGE_V = (11.0, 15.0)
P_RANGE_BAR = (6.0, 11.0)
T_RANGE_C = (20.0, 100.0)
BRAKE_VARIANTS = ("none", "opening", "closing", "both")


@dataclass(frozen=True)
class SynthConfig:
    """What to emulate (times [s], noise [A] and [m])."""

    effect: str = "none"
    strength: float = 0.0
    events: int = 12
    seed: int = 0
    lift: bool = True
    noise_current_A: float = 0.005
    noise_lift_m: float = 1e-6
    spread: float = 0.03
    sample_rate_hz: float = 100e3
    t_inj_range_s: tuple[float, float] = (3.5e-3, 5.0e-3)
    t_record_after_off_s: float = 3.5e-3
    spread_parameters: tuple[str, ...] = SPREAD_PARAMETERS


def _quantise(t: float, rate: float) -> float:
    return round(t * rate) / rate


def truth_parameters(spread: float, rng: np.random.Generator,
                     changes: Mapping[str, float] | None = None,
                     curves: Mapping[str, BHCurve] | None = None,
                     names: tuple[str, ...] = SPREAD_PARAMETERS) -> tuple[InjectorParameters, dict]:
    """The truth injector: default with a spread, then explicit changes and curves."""
    base = default_injector()
    scaled: dict[str, float] = {}
    for name in names:
        group, attr = name.split(".")
        v = getattr(getattr(base, group), attr)
        f = 1.0 + spread * float(np.clip(rng.standard_normal(), -2.5, 2.5))
        new = v * f
        if attr.startswith("k_res"):
            new = float(np.clip(new, 0.05, 0.95))
        scaled[name] = new
    scaled.update(changes or {})
    params = base.with_changes(**scaled)
    if curves:
        params = dataclasses.replace(params, magnetic=dataclasses.replace(params.magnetic, **curves))
    return params, scaled


def _lhs(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """One Latin-hypercube column: one value per stratum, strata shuffled."""
    u = (rng.permutation(n) + rng.random(n)) / n
    return lo + (hi - lo) * u


def draw_events(cfg: SynthConfig, rng: np.random.Generator) -> tuple[list[OperatingPoint], list[DrivePattern]]:
    """Operating points (Latin hypercube) and drive patterns (brake variants cycled)."""
    n, rate = cfg.events, cfg.sample_rate_hz
    us = _lhs(rng, n, *U_RANGE_V)
    ps = _lhs(rng, n, *P_RANGE_BAR)
    ts = _lhs(rng, n, *T_RANGE_C)
    ops = [OperatingPoint(round(float(u), 3), round(float(p), 3), round(float(t), 2))
           for u, p, t in zip(us, ps, ts, strict=False)]
    pats = []
    for k in range(n):
        t_inj = _quantise(rng.uniform(*cfg.t_inj_range_s), rate)
        variant = BRAKE_VARIANTS[k % len(BRAKE_VARIANTS)]
        pat = DrivePattern(t_inj_s=t_inj, t_record_after_off_s=_quantise(cfg.t_record_after_off_s, rate))
        t_po = t_bo = t_pc = t_bc = None
        if variant in ("opening", "both"):
            t_po = _quantise(rng.uniform(0.9e-3, 1.3e-3), rate)
            t_bo = _quantise(rng.uniform(0.08e-3, 0.2e-3), rate)
        if variant in ("closing", "both"):
            t_pc = _quantise(rng.uniform(0.3e-3, 0.7e-3), rate)
            t_bc = _quantise(rng.uniform(0.1e-3, 0.25e-3), rate)
        pats.append(pat.with_brakes(t_po, t_bo, t_pc, t_bc))
    return ops, pats


#: ``simulate-measurement --out X.mf4``: channel names and units of a data
#: logger (map them back with ``identify --channels``).
DAQ_CHANNEL_NAMES = {"u_coil_V": "CH1", "i_coil_A": "CH2", "lift_m": "Lift",
                     "coil_temp_C": "T_coil", "event": "Trigger"}
DAQ_CHANNEL_UNITS = {"i_coil_A": "mA", "lift_m": "um"}


def simulate_measurement(cfg: SynthConfig, out: str | Path,
                         truth_changes: Mapping[str, float] | None = None,
                         truth_curves: Mapping[str, BHCurve] | None = None,
                         truth_note: str = "") -> tuple[Path, Path]:
    """Write an emulated measurement and its truth sidecar; returns (file, sidecar)."""
    if cfg.effect != "none" and cfg.effect not in EFFECTS:
        raise ValueError(f"unknown effect {cfg.effect!r}; known: none, {', '.join(EFFECTS)}")
    if cfg.events < 1:
        raise ValueError(f"--events must be >= 1 (got {cfg.events})")
    for name in ("noise_current_A", "noise_lift_m", "spread"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0 (got {v!r})")
    effects = () if cfg.effect == "none" else (make_effect(cfg.effect, cfg.strength),)
    rng = np.random.default_rng(cfg.seed)
    params, scaled = truth_parameters(cfg.spread, rng, truth_changes, truth_curves,
                                      cfg.spread_parameters)
    ops, pats = draw_events(cfg, rng)
    traces = simulate_batch(params, ops, pats, effects=effects, sample_rate_hz=cfg.sample_rate_hz)
    events, truth_events = [], []
    for k, (op, pat, tr) in enumerate(zip(ops, pats, traces, strict=False)):
        n = tr.t_s.size
        i_meas = tr.i_coil_A + cfg.noise_current_A * rng.standard_normal(n)
        lift = tr.lift_m + cfg.noise_lift_m * rng.standard_normal(n) if cfg.lift else None
        events.append(MeasuredEvent(
            event=k, time_s=tr.t_s, u_coil_V=tr.u_coil_V, i_coil_A=i_meas, lift_m=lift,
            u_supply_V=np.full(n, op.u_supply_V), coil_temp_C=np.full(n, op.coil_temp_C),
            p_gas_bar=np.full(n, op.p_gas_bar), drive=tr.drive.astype(np.int64)))
        truth_events.append({
            "event": k, "u_supply_V": op.u_supply_V, "p_gas_bar": op.p_gas_bar,
            "coil_temp_C": op.coil_temp_C, "t_inj_s": pat.t_inj_s,
            "brake_open": None if pat.brake_open is None else dataclasses.asdict(pat.brake_open),
            "brake_close": None if pat.brake_close is None else dataclasses.asdict(pat.brake_close),
            "t_record_after_off_s": pat.t_record_after_off_s,
            "first_pole_impact_s": _impact_time(tr, "pole"),
            "first_seat_impact_s": _impact_time(tr, "seat"),
        })
    out = Path(out)
    metadata = {"sample_rate_hz": f"{cfg.sample_rate_hz:g}",
                "source": "bench-tool simulate-measurement (emulated test bench)"}
    if out.suffix.lower() == ".mf4":
        # As a data logger writes it: its own channel names and units (the
        # README's --channels example reads exactly these).
        from .mdf import write_mdf
        write_mdf(out, Measurement(metadata=metadata, events=tuple(events)),
                  names=DAQ_CHANNEL_NAMES, units=DAQ_CHANNEL_UNITS)
    else:
        write_measurement(out, events, metadata)
    side = truth_path(out)
    truth = {
        "measurement": out.name,
        "effect": cfg.effect, "strength": cfg.strength,
        "unit": EFFECTS[cfg.effect].unit if cfg.effect in EFFECTS else "",
        "seed": cfg.seed, "events": cfg.events, "lift_recorded": cfg.lift,
        "noise_current_A": cfg.noise_current_A, "noise_lift_m": cfg.noise_lift_m,
        "spread": cfg.spread, "truth_parameters": scaled,
        "truth_changes": dict(truth_changes or {}),
        "truth_curves": {k: {"source": c.source} for k, c in (truth_curves or {}).items()},
        "note": truth_note, "per_event": truth_events,
    }
    side.write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    return out, side


def _impact_time(tr, stop: str) -> float | None:
    im = tr.first_impact(stop)
    return None if im is None else float(im.t_s)


def truth_path(measurement: str | Path) -> Path:
    """The sidecar of FILE.csv / FILE.csv.gz: FILE.truth.json."""
    p = Path(measurement)
    name = p.name
    for suffix in (".csv.gz", ".gz", ".csv"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".truth.json")


def knee_curve(name: str, mu_r_initial: float, j_sat_T: float, sharpness: float,
               source: str) -> BHCurve:
    """A B-H curve with a sharper (or softer) knee than the arctan law (a shape the fit's
    B-H parametrisation cannot take): J = J_s * x / (1 + |x|^s)^(1/s), x = (mu_r - 1) mu_0 H / J_s."""
    h = np.concatenate([[0.0], np.geomspace(1.0, 4e5, 79)])
    x = (mu_r_initial - 1) * MU_0 * h / j_sat_T
    b = MU_0 * h + j_sat_T * x / (1 + x ** sharpness) ** (1 / sharpness)
    return BHCurve(name=name, h_A_per_m=tuple(h), b_T=tuple(b), source=source)


def truth_from_sidecar(path: str | Path) -> tuple[InjectorParameters, tuple]:
    """The truth plant (parameters, effects) of a sidecar written by :func:`simulate_measurement`.

    Replaced B-H curves are not stored (only their source) and cannot be rebuilt.
    """
    side = json.loads(Path(path).read_text(encoding="utf-8"))
    if side.get("truth_curves"):
        raise ValueError(f"{path}: the truth has replaced B-H curves, which the sidecar only names")
    changes = dict(side.get("truth_parameters", {})) | dict(side.get("truth_changes", {}))
    params = default_injector().with_changes(**changes)
    effects = () if side["effect"] == "none" else (make_effect(side["effect"], side["strength"]),)
    return params, effects
