"""Measurement files of a truth injector, in the project's exchange format.

Only the file format is shared with the project (the CSV writer of
``bench_tool.identify.measurement``); the signals come from
:mod:`truth_injector.model`.

- Noise: Gaussian, ``noise_i_A`` on the current (5 mA), ``noise_lift_m`` on
  the lift (1 um), ``noise_u_V`` on the coil voltage (0 by default).
- ``with_lift=False`` leaves the ``lift_m`` column out (current-only files).
- ``with_u_coil=False``: the format requires ``u_coil_V``, so such a file
  carries the *commanded* voltage there (the supply voltage while the supply
  is connected, 0 otherwise: what a bench without a coil-voltage probe knows
  from the gate signal), and says so in the metadata ``u_coil_recorded: false``.
  The clamp, the sense stage and the off-state resistance are then not
  visible in ``u_coil_V``; the ``drive`` column is always written.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from bench_tool.identify.measurement import MeasuredEvent, Measurement, write_measurement

from .model import TruthTrace, simulate
from .parameters import EFFECT_KNOBS, LIBRARY_EFFECTS, EventSpec, TruthInjector

NOISE_I_A = 5e-3
NOISE_LIFT_M = 1e-6
SAMPLE_RATE_HZ = 100e3


def simulate_events(inj: TruthInjector, specs: list[EventSpec],
                    sample_rate_hz: float = SAMPLE_RATE_HZ) -> list[TruthTrace]:
    """Noise-free traces of every event."""
    return [simulate(inj, spec, sample_rate_hz=sample_rate_hz) for spec in specs]


def _commanded_u(tr: TruthTrace) -> np.ndarray:
    return np.where(tr.drive == 1, tr.spec.u_supply_V, 0.0)


def to_measurement(inj: TruthInjector, traces: list[TruthTrace], seed: int = 0, *,
                   with_u_coil: bool = True, with_lift: bool = True, noise_i_A: float = NOISE_I_A,
                   noise_lift_m: float = NOISE_LIFT_M, noise_u_V: float = 0.0,
                   source: str = "truth injector (tests/truth_injector)") -> Measurement:
    """Noisy measurement of the traces (one event each, numbered from 0)."""
    rng = np.random.default_rng(seed)
    events = []
    for k, tr in enumerate(traces):
        n = tr.t_s.size
        u = tr.u_coil_V + noise_u_V * rng.standard_normal(n) if with_u_coil else _commanded_u(tr)
        i = tr.i_A + noise_i_A * rng.standard_normal(n)
        lift = tr.x_m + noise_lift_m * rng.standard_normal(n) if with_lift else None
        spec = tr.spec
        events.append(MeasuredEvent(
            event=k, time_s=tr.t_s, u_coil_V=u, i_coil_A=i, lift_m=lift,
            u_supply_V=np.full(n, spec.u_supply_V), coil_temp_C=np.full(n, spec.temp_C),
            p_gas_bar=np.full(n, spec.p_gas_bar), drive=tr.drive))
    rate = 1.0 / float(np.median(np.diff(traces[0].t_s)))
    meta = {"sample_rate_hz": f"{rate:.6g}", "source": source,
            "u_coil_recorded": "true" if with_u_coil else "false",
            "lift_recorded": "true" if with_lift else "false"}
    if inj.seed is not None:
        meta["truth_seed"] = str(inj.seed)
    return Measurement(metadata=meta, events=tuple(events))


def truth_record(inj: TruthInjector, traces: list[TruthTrace], **settings) -> dict:
    """The truth as plain data: parameters, effects, per-event operating points and timings."""
    active = inj.effects.active()
    per_event = []
    for k, tr in enumerate(traces):
        spec = tr.spec
        first = {stop: next((im for im in tr.impacts if im.stop == stop), None) for stop in ("pole", "seat")}
        per_event.append({
            "event": k, **asdict(spec),
            "r_coil_ohm": inj.coil.resistance_ohm(spec.temp_C),
            "t_open_s": tr.t_open_s, "t_closed_s": tr.t_closed_s, "t_leave_seat_s": tr.t_leave_seat_s,
            "n_impacts": len(tr.impacts),
            "first_pole_impact_v_m_s": None if first["pole"] is None else first["pole"].v_before_m_s,
            "first_seat_impact_v_m_s": None if first["seat"] is None else first["seat"].v_before_m_s,
        })
    return {
        "generator": "tests/truth_injector",
        "injector": inj.to_dict(),
        "effects": {name: getattr(inj.effects, EFFECT_KNOBS[name]) for name in active},
        "effects_in_library": [n for n in active if n in LIBRARY_EFFECTS],
        "effects_outside_library": [n for n in active if n not in LIBRARY_EFFECTS],
        "summary": {
            "stroke_m": inj.mechanics.stroke_m, "r20_ohm": inj.coil.r20_ohm,
            "n_turns": inj.magnetics.n_turns, "mass_kg": inj.mechanics.mass_kg,
            "k_spring_N_per_m": inj.mechanics.k_spring_N_per_m, "preload_N": inj.mechanics.preload_N,
            "k_gas_N_per_bar": inj.mechanics.k_gas_N_per_bar, "u_clamp_V": inj.power_stage.u_clamp_V,
            "sense_stage": inj.power_stage.sense_stage,
        },
        "settings": settings,
        "per_event": per_event,
    }


def write_case(path: str | Path, inj: TruthInjector, specs: list[EventSpec], seed: int = 0, *,
               with_u_coil: bool = True, with_lift: bool = True, noise_i_A: float = NOISE_I_A,
               noise_lift_m: float = NOISE_LIFT_M, noise_u_V: float = 0.0,
               traces: list[TruthTrace] | None = None) -> tuple[Path, Path]:
    """Write ``path`` (measurement CSV, gzip for ``.gz``) and ``<stem>.truth.json`` beside it.

    :param traces: reuse already simulated traces of ``specs`` (e.g. to write
        the with/without-lift variants of one simulation).
    :returns: (measurement file, truth file).
    """
    path = Path(path)
    traces = traces if traces is not None else simulate_events(inj, specs)
    m = to_measurement(inj, traces, seed, with_u_coil=with_u_coil, with_lift=with_lift, noise_i_A=noise_i_A,
                       noise_lift_m=noise_lift_m, noise_u_V=noise_u_V)
    write_measurement(path, m)
    settings = {"seed": seed, "with_u_coil": with_u_coil, "with_lift": with_lift, "noise_i_A": noise_i_A,
                "noise_lift_m": noise_lift_m, "noise_u_V": noise_u_V, "measurement": path.name}
    truth = truth_file(path)
    truth.write_text(json.dumps(truth_record(inj, traces, **settings), indent=2) + "\n", encoding="utf-8")
    return path, truth


def truth_file(measurement: str | Path) -> Path:
    """``FILE.truth.json`` next to ``FILE.csv`` / ``FILE.csv.gz`` / ``FILE.mf4``."""
    p = Path(measurement)
    name = p.name
    for suffix in (".csv.gz", ".gz", ".csv", ".mf4", ".mdf"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".truth.json")


def read_truth(path: str | Path) -> tuple[TruthInjector, dict]:
    """The injector and the whole record of a truth JSON (or of its measurement file)."""
    p = Path(path)
    if not p.name.endswith(".truth.json"):
        p = truth_file(p)
    record = json.loads(p.read_text(encoding="utf-8"))
    return TruthInjector.from_dict(record["injector"]), record
