#!/usr/bin/env python3
"""Record ``Ecu.step()`` reference results for the regression test.

Runs a fixed set of scenarios (seeds, operating-point changes, a supply
step, mode changes, a manual pattern, a bench reinitialisation, the safe
state, the power thermal model, ideal converters) for a fixed number of
cycles and stores every per-cycle output (patterns, measured and true
energies, optimiser states, iterations and reasons, temperatures, impact
velocities, rebounds, the status and the decision strings) to
``tests/data/ecu_step_reference_<scenario>.npz``.
``tests/test_ecu_step_regression.py`` replays the same scenarios and
compares: floats within rtol 1e-9, discrete fields and strings exactly.

Regenerate on purpose, after an intended change of the controller's
behaviour (and say so in the commit message)::

    .venv/bin/python scripts/record_ecu_reference.py            # all scenarios
    .venv/bin/python scripts/record_ecu_reference.py --only supply_step

The scenario definitions live in :data:`SCENARIOS` here; the test imports
them from this file, so script and test cannot drift apart.

Exit codes: 0 written, 2 usage.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = REPO / "tests" / "data"
sys.path.insert(0, str(REPO))

from ecu_emulator.ecu import Ecu, EcuConfig, ThermalModel  # noqa: E402
from ecu_emulator.ecu_types import (ControlMode, CycleReport, OperatingPointCommand,  # noqa: E402
                                    PulsePatternUs)

#: Float fields of a CylinderReport, in the stored column order.
CYL_FLOAT_FIELDS = ("t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us", "w_open", "w_close",
                    "w_open_true", "w_close_true", "coil_temp_est_C",
                    "impact_velocity_open_m_s", "impact_velocity_close_m_s",
                    "rebound_open_m", "rebound_close_m", "coil_temp_true_C")
#: Discrete fields of a CylinderReport (enums as their DBC values).
CYL_INT_FIELDS = ("cylinder", "iter_open", "iter_close", "state_open", "state_close",
                  "reinit_reason_open", "reinit_reason_close")
#: Float fields of the status (and the cycle's time stamp).
STATUS_FLOAT_FIELDS = ("t_s", "u_supply_meas_V", "p_gas_meas_bar", "n_engine_rpm",
                       "t_inj_us")
STATUS_INT_FIELDS = ("cycle", "mode", "safe_state")

#: An action before a given cycle: called with the Ecu.
Action = Callable[[Ecu], None]


@dataclass(frozen=True)
class Scenario:
    """``cycles`` steps of ``Ecu(config(), seed)``; ``actions[k]`` runs before step k."""

    name: str
    seed: int
    cycles: int
    config: Callable[[], EcuConfig] = EcuConfig
    actions: dict[int, Action] = field(default_factory=dict)


def _op(**kw) -> Action:
    return lambda ecu: ecu.set_operating_point(OperatingPointCommand(**kw))


def _seq(*actions: Action) -> Action:
    def run(ecu: Ecu) -> None:
        for a in actions:
            a(ecu)
    return run


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("default_seed0", 0, 80),
    Scenario("default_seed3", 3, 60),
    Scenario("supply_step", 5, 90, actions={30: _op(u_supply_V=10.0)}),
    Scenario("operating_points", 1, 110, actions={
        25: _op(T_coil_degC=70.0), 50: _op(p_gas_bar=9.0, u_supply_V=13.0),
        75: _op(n_engine_rpm=5000.0, t_inj_us=3500.0), 95: _op(u_supply_V=15.5)}),
    Scenario("modes", 7, 90, actions={
        20: lambda e: e.set_mode(ControlMode.CLOSED_LOOP_1D),
        40: lambda e: e.set_mode(ControlMode.TABLE_ONLY),
        55: lambda e: e.set_mode(ControlMode.OFF),
        65: lambda e: e.set_mode(ControlMode.CLOSED_LOOP_2D)}),
    Scenario("manual_and_reinit", 8, 80, actions={
        20: lambda e: e.set_manual_pattern(2, PulsePatternUs(1200.0, 150.0, 400.0, 200.0)),
        35: lambda e: e.set_manual_pattern(None, None),
        50: lambda e: e.request_reinit(),
        60: lambda e: e.request_reinit(3, "closing")}),
    Scenario("safe_state", 9, 60, actions={
        20: lambda e: e.enter_safe_state("test"),
        30: _op(u_supply_V=12.5),
        40: lambda e: e.leave_safe_state()}),
    Scenario("power_thermal_ideal", 4, 70,
             config=lambda: EcuConfig(thermal=ThermalModel(mode="power"), noise=False,
                                      gas_ripple_rel=0.0),
             actions={35: _seq(_op(T_coil_degC=40.0), _op(u_supply_V=12.0))}),
)


def run_scenario(sc: Scenario) -> dict[str, np.ndarray]:
    """Run one scenario; returns the arrays stored in its reference file."""
    ecu = Ecu(sc.config(), seed=sc.seed)
    reports: list[CycleReport] = []
    for k in range(sc.cycles):
        if k in sc.actions:
            sc.actions[k](ecu)
        reports.append(ecu.step())
    return reports_to_arrays(reports)


def reports_to_arrays(reports: list[CycleReport]) -> dict[str, np.ndarray]:
    """The per-cycle outputs as arrays (cycles x cylinders x fields)."""
    cyl_f, cyl_i, st_f, st_i, manual, decisions = [], [], [], [], [], []
    for r in reports:
        rows_f, rows_i = [], []
        for c in r.cylinders:
            vals = dict(vars(c.pattern), **{k: v for k, v in vars(c).items() if k != "pattern"})
            rows_f.append([float(vals[n]) for n in CYL_FLOAT_FIELDS])
            rows_i.append([int(vals[n]) for n in CYL_INT_FIELDS])
        cyl_f.append(rows_f)
        cyl_i.append(rows_i)
        s = r.status
        st_f.append([r.t_s, s.u_supply_meas_V, s.p_gas_meas_bar, s.n_engine_rpm, s.t_inj_us])
        st_i.append([r.cycle, int(s.mode), int(s.safe_state)])
        manual.append(list(s.manual_override))
        decisions.append(list(r.decisions))
    return {"cyl_float": np.array(cyl_f), "cyl_int": np.array(cyl_i, dtype=np.int64),
            "status_float": np.array(st_f), "status_int": np.array(st_i, dtype=np.int64),
            "manual": np.array(manual, dtype=bool),
            "decisions": np.array(json.dumps(decisions))}


def reference_path(name: str) -> Path:
    return DATA_DIR / f"ecu_step_reference_{name}.npz"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", metavar="SCENARIO",
                    help="record only this scenario (repeatable)")
    args = ap.parse_args(argv)
    names = [s.name for s in SCENARIOS]
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        print(f"record_ecu_reference: unknown scenario(s) {', '.join(unknown)}; "
              f"known: {', '.join(names)}", file=sys.stderr)
        return 2
    DATA_DIR.mkdir(parents=True, exist_ok=True)
    for sc in SCENARIOS:
        if args.only and sc.name not in args.only:
            continue
        arrays = run_scenario(sc)
        path = reference_path(sc.name)
        np.savez_compressed(path, **arrays)
        print(f"{path.relative_to(REPO)}: {sc.cycles} cycles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
