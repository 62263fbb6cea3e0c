"""Close the loop: the controller's base-value table from the identified model.

:func:`write_lut` calibrates the base-value table (paper section 4.3,
Eqs. 17-18) on the corrected model -- the fitted parameters *and* the added
effects -- with the project's calibration
(:func:`ecu_emulator.controller.calibration.calibrate`), and writes it where
``EcuConfig.lut_path`` can load it.

:func:`closed_loop_check` runs the emulated ECU (``ecu_emulator.ecu.Ecu``)
on a given truth plant with two tables (e.g. from the corrected and from the
uncorrected model) and reports, per operating point, the true bouncing
energy (Eq. 15) of the first cycle after the (power-up) reinitialisation and
the cycles until the energy is within 10 % of the achievable reduction.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ecu_emulator.controller.calibration import DEFAULT_GRID, SearchSpace, calibrate
from ecu_emulator.controller.lookup_table import LUTGrid
from ecu_emulator.plant import Effect, InjectorParameters, OperatingPoint


def calibrate_table(params: InjectorParameters, effects: Sequence[Effect], quick: bool = False):
    """The base-value table (``BaseTable``) of a plant model (params + effects)."""
    grid, space = DEFAULT_GRID, SearchSpace()
    if quick:
        grid = LUTGrid((10.0, 16.0), (6.0, 11.0), (0.0, 120.0))
        space = SearchSpace(coarse_s=40e-6, fine_s=10e-6)
    return calibrate(grid, params=params, space=space, verbose=False, effects=tuple(effects))


def write_lut(result, out: str | Path, quick: bool = False) -> dict:
    """Calibrate the table on ``result``'s corrected model and save it to ``out`` (.json/.npz)."""
    out = Path(out)
    if out.suffix not in (".json", ".npz"):
        raise ValueError("use a .json or .npz file name")
    params, effects = result.after.space.build(result.after.fit.values)
    table = calibrate_table(params, effects, quick)
    paths = table.save(out)
    return {"path": str(paths[0]), "onset_path": str(paths[1]), "quick": quick,
            "effects": [{"name": e.name} | asdict(e) for e in effects]}


@dataclass
class LoopRun:
    """True energies (Eq. 15) per cycle of one stop with one table."""

    w: list[float]
    first: float
    cycles_to_converge: int | None


def _run(table_path: Path, truth: InjectorParameters, effects: Sequence[Effect],
         op: OperatingPoint, cycles: int, seed: int) -> tuple[list[float], list[float]]:
    """True energies (opening, closing) per cycle from the first cycle that fires the
    table's brake pulse (the ECU's first event after power-up has no brake: it needs
    that event to observe the operating point and the motion onsets)."""
    from ecu_emulator.ecu import Ecu, EcuConfig, ScatterSpec, ThermalModel

    cfg = EcuConfig(n_cylinders=1, firing_order=(1,), scatter=ScatterSpec(0.0, 0.0, 0.0),
                    initial_op=op, lut_path=table_path, effects=tuple(effects),
                    thermal=ThermalModel(mode="ramp", ramp_K_per_s=1e-9))
    ecu = Ecu(cfg, seed=seed)
    ecu.plants = (truth,)          # the plant that produced the data (emulator-side truth)
    w_o, w_c = [], []
    for _ in range(cycles + 1):
        rep = ecu.step().cylinders[0]
        if rep.pattern.t_b_o_us > 0 and not w_o or w_o:
            w_o.append(float(rep.w_open_true))
        if rep.pattern.t_b_c_us > 0 and not w_c or w_c:
            w_c.append(float(rep.w_close_true))
    return w_o[:cycles], w_c[:cycles]


def _converged(w: list[float], w_ref: float, w_start: float) -> int | None:
    """Cycles (1-based) until W <= w_ref + 0.1 (w_start - w_ref), staying there for 3 cycles."""
    level = w_ref + 0.1 * max(w_start - w_ref, 0.0)
    for k in range(len(w)):
        if all(x <= level for x in w[k:k + 3]):
            return k + 1
    return None


def closed_loop_check(truth: InjectorParameters, effects: Sequence[Effect],
                      tables: dict[str, Path], ops: Sequence[OperatingPoint],
                      cycles: int = 30, seed: int = 0) -> dict:
    """Per operating point and stop: first-cycle energy and cycles to converge per table."""
    out = {}
    for op in ops:
        runs = {name: _run(Path(p), truth, effects, op, cycles, seed) for name, p in tables.items()}
        key = f"{op.u_supply_V:g} V, {op.p_gas_bar:g} bar, {op.coil_temp_C:g} degC"
        out[key] = {}
        for s, stop in enumerate(("opening", "closing")):
            series = {name: r[s] for name, r in runs.items()}
            w_ref = min(min(v) for v in series.values())
            w_start = max(v[0] for v in series.values())
            out[key][stop] = {name: {"first_cycle_w": v[0],
                                     "cycles_to_converge": _converged(v, w_ref, w_start),
                                     "w": v} for name, v in series.items()}
    return out


def summarise_check(check: dict) -> dict:
    """Mean first-cycle energy and mean cycles to converge per table (None counts as the run length)."""
    acc: dict[str, dict[str, list]] = {}
    for per_op in check.values():
        for per_stop in per_op.values():
            for name, r in per_stop.items():
                a = acc.setdefault(name, {"first": [], "cycles": []})
                a["first"].append(r["first_cycle_w"])
                n = r["cycles_to_converge"]
                a["cycles"].append(len(r["w"]) if n is None else n)
    return {name: {"mean_first_cycle_w": float(np.mean(a["first"])),
                   "mean_cycles_to_converge": float(np.mean(a["cycles"]))}
            for name, a in acc.items()}
