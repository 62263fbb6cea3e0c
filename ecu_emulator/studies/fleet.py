"""Fleet study: the closed loop on many injectors drawn from the production spread.

Specification:

* Injector ``i`` of a study seeded ``S`` is a one-cylinder :class:`Ecu`
  seeded from :func:`.engine.task_seed` (S, i): its plant is drawn from the
  ECU's manufacturing scatter (:class:`ScatterSpec`: coil resistance, spring
  preload, restitution) and its acquisition noise and rail-pressure ripple
  come from the same seed. The result of an injector depends on (S, i) and
  the study's settings only.
* The injector runs a schedule of :class:`FleetStep` (from a scenario file,
  or :func:`default_steps`), stepped directly (no CAN): ``set`` (operating
  point command, bench field names as in the scenario format), ``mode``,
  ``reinit``, ``pattern`` (a manual pattern or "clear") and ``cycles`` (N
  engine cycles). The coil temperature steps to a set temperature (no
  ramp; the event of the cycle in which it is set still fires at the old
  one). ``max_cycles_per_point`` cuts every operating point short.
* Each ``set`` that changes supply, pressure, temperature or injection time
  starts an operating point. Per operating point and stop ("opening",
  "closing"), against ``W_best`` (:func:`.metrics.best_achievable` with
  :data:`.metrics.FLEET_SEARCH`: located on 20/5 us grids at the nominal
  pressure, polished on 10/2/1 us grids within +-40 us, expected over the
  ripple):
  ``cycles_to_converge`` (measurements from the change until the true
  energy W <= 1.1 W_best; measurement 1 is the first event at the new
  point; None = never), ``mean_over_best`` (mean W / W_best),
  ``final_over_best`` (median of the last 5 W / W_best) and
  ``cliff_hits`` (cycles with W >= half the energy without a brake pulse:
  the brake missed and the needle hit at full speed).
* :func:`run_injector` is the engine's task (pure, JSON-ready result);
  :func:`summarize` reduces the injectors to quantiles and counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..controller.calibration import SearchSpace
from ..ecu import Ecu, EcuConfig, ScatterSpec, ThermalModel
from ..ecu_types import ControlMode, OperatingPointCommand, PulsePatternUs, UnsafePatternError
from ..plant import OperatingPoint
from .engine import task_seed
from .metrics import FLEET_SEARCH, STOPS, TwoStageSearch, best_achievable, cycles_until

__all__ = ["FleetSpec", "FleetStep", "InjectorTask", "default_steps", "run_injector",
           "summarize", "SET_FIELDS"]

#: Scenario "set" keys -> OperatingPointCommand fields.
SET_FIELDS = {"n_engine_rpm": "n_engine_rpm", "t_inj_us": "t_inj_us",
              "u_supply_V": "u_supply_V", "p_gas_bar": "p_gas_bar",
              "T_coil_degC": "T_coil_degC"}
ACTIONS = ("set", "mode", "reinit", "pattern", "cycles")
FINAL_CYCLES = 5


@dataclass(frozen=True)
class FleetStep:
    """One step of an injector's schedule (see the module docstring)."""

    action: str
    arg: Any

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"FleetStep action must be one of {', '.join(ACTIONS)}")


def default_steps(cycles: int = 30) -> tuple[FleetStep, ...]:
    """The default schedule: the Fig. 5 point at 12 V, a first visit of
    13.5 V, a step to 10 V; ``cycles`` engine cycles each."""
    base = {"n_engine_rpm": 3000, "t_inj_us": 4500, "u_supply_V": 12.0, "p_gas_bar": 9.3,
            "T_coil_degC": 58.7}
    return (FleetStep("set", base), FleetStep("mode", "closed_loop_2d"),
            FleetStep("cycles", cycles), FleetStep("set", {"u_supply_V": 13.5}),
            FleetStep("cycles", cycles), FleetStep("set", {"u_supply_V": 10.0}),
            FleetStep("cycles", cycles))


@dataclass(frozen=True)
class FleetSpec:
    """The settings every injector of a study shares."""

    steps: tuple[FleetStep, ...] = field(default_factory=default_steps)
    seed: int = 0
    max_cycles_per_point: int | None = None
    scatter: ScatterSpec = field(default_factory=ScatterSpec)
    space: SearchSpace | TwoStageSearch = FLEET_SEARCH
    converge_factor: float = 1.1
    cliff_fraction: float = 0.5


@dataclass(frozen=True)
class InjectorTask:
    """Injector ``index`` of the study ``spec``."""

    index: int
    spec: FleetSpec


def injector_ecu(spec: FleetSpec, index: int) -> Ecu:
    """The one-cylinder ECU of injector ``index`` (seeded from (seed, index))."""
    seed = int(task_seed(spec.seed, index).generate_state(1, np.uint64)[0])
    cfg = EcuConfig(n_cylinders=1, firing_order=(1,), scatter=spec.scatter,
                    thermal=ThermalModel(mode="ramp", ramp_K_per_s=math.inf))
    return Ecu(cfg, seed=seed)


@dataclass
class _Point:
    op: OperatingPoint
    t_inj_us: float
    start: int
    w: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STOPS})


def _set_command(arg: dict) -> OperatingPointCommand:
    unknown = set(arg) - set(SET_FIELDS)
    if unknown:
        raise ValueError(f"set: unknown key(s) {sorted(unknown)}")
    return OperatingPointCommand(**{SET_FIELDS[k]: float(v) for k, v in arg.items()})


def _apply(ecu: Ecu, step: FleetStep) -> None:
    """A non-cycle step on the ECU (a refused manual pattern is skipped, as
    the bench would see it rejected)."""
    a, arg = step.action, step.arg
    if a == "set":
        ecu.set_operating_point(_set_command(arg))
    elif a == "mode":
        ecu.set_mode(ControlMode[str(arg).upper()])
    elif a == "reinit":
        stop = None if arg == "all" else arg.get("stop")
        ecu.request_reinit(None, None if stop == "both" else stop)
    elif a == "pattern":
        if arg == "clear":
            ecu.set_manual_pattern(None, None)
        else:
            try:
                ecu.set_manual_pattern(None, PulsePatternUs(
                    float(arg["t_p_o_us"]), float(arg["t_b_o_us"]), float(arg["t_p_c_us"]),
                    float(arg["t_b_c_us"])))
            except UnsafePatternError:
                pass


def run_schedule(ecu: Ecu, spec: FleetSpec) -> list[_Point]:
    """Run the steps; the per-cycle true energies of each operating point
    (points without a cycle are dropped)."""
    op0 = ecu.config.initial_op
    target = {"u_supply_V": op0.u_supply_V, "p_gas_bar": op0.p_gas_bar,
              "coil_temp_C": op0.coil_temp_C, "t_inj_us": ecu.t_inj_us}
    points: list[_Point] = []
    cycle = 0

    def new_point() -> None:
        points.append(_Point(OperatingPoint(target["u_supply_V"], target["p_gas_bar"],
                                            target["coil_temp_C"]), target["t_inj_us"], cycle))

    for step in spec.steps:
        if step.action != "cycles":
            _apply(ecu, step)
            if step.action == "set":
                cmd = vars(_set_command(step.arg))
                changed = {k: v for k, v in cmd.items()
                           if k in target and v is not None and v != target[k]}
                target.update(changed)
                if changed or not points:
                    new_point()
            continue
        if not points:
            new_point()
        pt = points[-1]
        n = int(step.arg)
        if spec.max_cycles_per_point is not None:
            n = min(n, spec.max_cycles_per_point - len(pt.w["opening"]))
        for _ in range(max(n, 0)):
            cr = ecu.step().cylinders[0]
            pt.w["opening"].append(float(cr.w_open_true))
            pt.w["closing"].append(float(cr.w_close_true))
            cycle += 1
    return [p for p in points if p.w["opening"]]


def _score(w: list[float], w_best: float, w_nb: float, spec: FleetSpec) -> dict:
    arr = np.asarray(w)
    cyc = cycles_until(arr, spec.converge_factor * w_best, [0])[0]
    return {"cycles_to_converge": cyc, "never_converged": cyc is None,
            "w_best": w_best, "w_no_brake": w_nb,
            "mean_over_best": float(np.mean(arr) / w_best),
            "final_over_best": float(np.median(arr[-FINAL_CYCLES:]) / w_best),
            "cliff_hits": int(np.sum(arr >= spec.cliff_fraction * w_nb))}


def run_injector(task: InjectorTask) -> dict:
    """One injector through the schedule, scored per operating point and
    stop (the engine's task; see the module docstring)."""
    spec = task.spec
    ecu = injector_ecu(spec, task.index)
    plant = ecu.plants[0]
    points = run_schedule(ecu, spec)
    no_brake = PulsePatternUs(0.0, 0.0, 0.0, 0.0)
    bests: dict[tuple, Any] = {}
    out_points: list[dict[str, Any]] = []
    for pt in points:
        key = (pt.op, pt.t_inj_us)
        if key not in bests:
            ecu.set_operating_point(OperatingPointCommand(t_inj_us=pt.t_inj_us))
            bests[key] = best_achievable(plant, pt.op, ecu.drive_pattern(no_brake), spec.space,
                                         ecu.config.gas_ripple_rel)
        best = bests[key]
        out_points.append({
            "op": {"u_supply_V": pt.op.u_supply_V, "p_gas_bar": pt.op.p_gas_bar,
                   "coil_temp_C": pt.op.coil_temp_C, "t_inj_us": pt.t_inj_us},
            "start_cycle": pt.start, "n_cycles": len(pt.w["opening"]),
            "y_best_us": {s: list(best.y_best_us[s]) for s in STOPS},
            "stops": {s: _score(pt.w[s], best.w_best[s], best.w_no_brake[s], spec)
                      for s in STOPS}})
    stops = [(p, s) for p in out_points for s in STOPS]
    return {
        "index": task.index,
        "injector": {"r20_ohm": plant.coil.r20_ohm, "f_preload_N": plant.mechanics.f_preload_N,
                     "k_res_upper": plant.mechanics.k_res_upper,
                     "k_res_lower": plant.mechanics.k_res_lower},
        "cycles_to_converge": {s: [p["stops"][s]["cycles_to_converge"] for p in out_points]
                               for s in STOPS},
        "mean_over_best": {s: [p["stops"][s]["mean_over_best"] for p in out_points]
                           for s in STOPS},
        "final_over_best": {s: [p["stops"][s]["final_over_best"] for p in out_points]
                            for s in STOPS},
        "cliff_hits": sum(p["stops"][s]["cliff_hits"] for p, s in stops),
        "never_converged": sum(p["stops"][s]["never_converged"] for p, s in stops),
        "points": out_points,
        "trajectory": {s: [w for pt in points for w in pt.w[s]] for s in STOPS},
    }


def _quantiles(values: Sequence[float]) -> dict | None:
    if not values:
        return None
    q = np.quantile(np.asarray(values, float), [0.0, 0.05, 0.5, 0.95, 1.0])
    return {"min": float(q[0]), "p05": float(q[1]), "median": float(q[2]),
            "p95": float(q[3]), "max": float(q[4]), "mean": float(np.mean(values))}


def summarize(injectors: Sequence[dict], n_failed: int = 0) -> dict:
    """Quantiles over the fleet per stop (cycles to converge of the episodes
    that converged; energy ratios) and the counts of failures: tasks that
    raised (``n_failed``), episodes that never converged, injectors with a
    cliff hit."""
    out: dict[str, Any] = {"injectors": len(injectors), "failed_tasks": n_failed}
    for s in STOPS:
        cyc = [c for inj in injectors for c in inj["cycles_to_converge"][s]]
        out[s] = {"cycles_to_converge": _quantiles([c for c in cyc if c is not None]),
                  "never_converged": sum(c is None for c in cyc), "episodes": len(cyc),
                  "mean_over_best": _quantiles([x for inj in injectors
                                                for x in inj["mean_over_best"][s]]),
                  "final_over_best": _quantiles([x for inj in injectors
                                                 for x in inj["final_over_best"][s]])}
    out["never_converged_episodes"] = sum(inj["never_converged"] for inj in injectors)
    out["injectors_never_converged"] = sum(inj["never_converged"] > 0 for inj in injectors)
    out["cliff_hits"] = sum(inj["cliff_hits"] for inj in injectors)
    out["injectors_with_cliff_hits"] = sum(inj["cliff_hits"] > 0 for inj in injectors)
    return out
