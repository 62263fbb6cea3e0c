"""A steppable four-cylinder ECU: plants, acquisition, eight optimisers.

``Ecu.step()`` is one engine cycle (paper section 6, Fig. 11: one
measurement per cycle, 25 Hz at 3000 rpm): every cylinder fires once in
firing order, the four plant events run in ONE ``simulate_batch`` call (both
cores), the acquisition samples them, each cylinder's controller reconstructs
the needle position, computes its two Eq. 16 energies and tells its two DFP
optimisers (the paper's eight concurrent optimisations), and the fuzzy
supervisor decides on reinitialisations from the measured operating point.
No CAN and no wall-clock time: tests and benchmarks drive it directly; the
CAN node (``can_node.py``) puts it behind the bus.

The emulated world (what a real ECU cannot see, used for the plant and the
"true" report fields only):

* one plant per cylinder with its own seeded manufacturing scatter
  (:class:`ScatterSpec`: coil resistance, spring preload, restitution);
* the supply voltage (set), the rail pressure (set, with a seeded
  cycle-to-cycle ripple) and each coil's temperature, which follows either a
  set ramp toward the commanded value or the power dissipated in the coil
  (:class:`ThermalModel`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .controller.acquisition import Acquisition, AcquisitionConfig
from .controller.channel import (BaseTable, ChannelConfig, CylinderController, SafeLimits,
                                 default_table_path)
from .controller.strategies import check_strategy
from .controller.supervisor import Decision, FuzzySupervisor, SupervisorConfig, SupervisorInput
from .ecu_types import (ControlMode, CycleReport, CylinderReport, EcuStatus,
                        OperatingPointCommand, PulsePatternUs, ReinitReason)
from .plant import (BrakePulse, DrivePattern, Effect, InjectorParameters, OperatingPoint, Trace,
                    default_injector, simulate_batch, simulate_batch_driven)

__all__ = ["Ecu", "EcuConfig", "ScatterSpec", "ThermalModel", "OPERATING_RANGES", "key_on_traces"]

US = 1e-6
#: The key-on diagnostic's sense-stage pulse and the record after it [s]
#: (:meth:`Ecu.key_on`): ~25 L/R time constants, then 6 ms of settled current.
KEY_ON_PULSE_S = 10e-3
KEY_ON_TAIL_S = 0.5e-3

#: Allowed ranges of the operating-point command (field: (lo, hi) in its unit).
#: Sources: a 12 V vehicle net incl. cranking dips and jump starts (8-18 V);
#: the rail sensor and regulator range (3-15 bar); coil temperatures of an
#: engine bay (-40-150 degC); the engine's speed range; injection durations
#: from idle to full load (1-20 ms, further limited by the cycle period).
OPERATING_RANGES = {
    "u_supply_V": (8.0, 18.0),
    "p_gas_bar": (3.0, 15.0),
    "T_coil_degC": (-40.0, 150.0),
    "n_engine_rpm": (500.0, 7000.0),
    "t_inj_us": (1000.0, 20000.0),
}


@dataclass(frozen=True)
class ScatterSpec:
    """Manufacturing scatter per injector, uniform within +-the given
    fractions (the brief's example: +-10 % coil resistance, +-5 % spring
    preload, +-10 % restitution), seeded by the Ecu's seed. 0 = identical
    injectors."""

    r_coil_rel: float = 0.10
    preload_rel: float = 0.05
    restitution_rel: float = 0.10

    def __post_init__(self) -> None:
        for name in ("r_coil_rel", "preload_rel", "restitution_rel"):
            if not 0.0 <= getattr(self, name) < 0.5:
                raise ValueError(f"ScatterSpec.{name} must be in [0, 0.5)")

    def draw(self, base: InjectorParameters, rng: np.random.Generator) -> InjectorParameters:
        """One injector drawn from the scatter around ``base``."""
        u = rng.uniform(-1.0, 1.0, size=3)
        m = base.mechanics
        k_up = min(m.k_res_upper * (1 + self.restitution_rel * u[2]), 0.95)
        k_lo = min(m.k_res_lower * (1 + self.restitution_rel * u[2]), 0.95)
        return base.with_changes(**{
            "coil.r20_ohm": base.coil.r20_ohm * (1 + self.r_coil_rel * u[0]),
            "mechanics.f_preload_N": m.f_preload_N * (1 + self.preload_rel * u[1]),
            "mechanics.k_res_upper": k_up, "mechanics.k_res_lower": k_lo})


@dataclass(frozen=True)
class ThermalModel:
    """How each coil's true temperature evolves.

    ``mode="ramp"``: it moves toward the commanded ``T_coil_degC`` at
    ``ramp_K_per_s`` (a warm-up as a set ramp; ``inf`` = a step).
    ``mode="power"``: a first-order model, ``tau dT/dt = T_head + r_th P -
    T`` with ``P`` the coil's mean dissipated power (its events' integral of
    R i^2 per cycle period) and ``T_head`` the commanded ``T_coil_degC``.
    Assumptions: ``r_th_K_per_W`` 10 K/W coil to head, ``tau_s`` 60 s (a
    potted coil of some 20 g), i.e. some +30 K at 3 W.
    """

    mode: str = "ramp"
    ramp_K_per_s: float = 4.0
    r_th_K_per_W: float = 10.0
    tau_s: float = 60.0

    def __post_init__(self) -> None:
        if self.mode not in ("ramp", "power"):
            raise ValueError("ThermalModel.mode must be 'ramp' or 'power'")
        if not self.ramp_K_per_s > 0 or not self.tau_s > 0 or self.r_th_K_per_W < 0:
            raise ValueError("ThermalModel needs ramp_K_per_s > 0, tau_s > 0, r_th_K_per_W >= 0")


@dataclass(frozen=True)
class EcuConfig:
    """Configuration of the emulated engine and its ECU.

    - ``n_cylinders``, ``firing_order`` (1-based): the paper's A4 1.8 l
      engine, 1-3-4-2.
    - ``n_engine_rpm``: 3000 rpm = 25 Hz cycles (Fig. 11);
      ``t_inj_us``: the main pulse (the plant's default 4.5 ms);
      ``t_record_after_off_us``: acquisition after switch-off (3.5 ms).
    - ``scatter``, ``noise`` (ADC noise, offsets, gains on/off),
      ``acquisition`` (converter specs; None = defaults with ``noise``).
    - ``initial_op``: the operating point at start (the plant's Fig. 5
      point); ``gas_ripple_rel``: RMS cycle-to-cycle rail pressure ripple
      (0.5 %; the paper: changes < 2 % of the set point, clipped there).
    - ``thermal``: :class:`ThermalModel`.
    - ``lut_path``: base-value table (None = the shipped one).
    - ``mode``: initial :class:`ControlMode`.
    - ``channel``, ``supervisor``: controller tuning.
    - ``effects``: plant effects beyond the paper (a "truth" plant).
    - ``temperature_bias_C``: a deliberate error of every Eq. 14 estimate
      (observer-robustness studies).
    - ``key_on_diagnostic``: before the first injection, measure each
      coil's resistance with a sense-stage pulse through the plant and the
      acquisition (:meth:`Ecu.key_on`), so the first event is braked from
      the onsets it predicts (False: the first event fires no brake).
    """

    n_cylinders: int = 4
    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    n_engine_rpm: float = 3000.0
    t_inj_us: float = 4500.0
    t_record_after_off_us: float = 3500.0
    scatter: ScatterSpec = field(default_factory=ScatterSpec)
    noise: bool = True
    acquisition: AcquisitionConfig | None = None
    initial_op: OperatingPoint = field(default_factory=OperatingPoint)
    gas_ripple_rel: float = 0.005
    thermal: ThermalModel = field(default_factory=ThermalModel)
    lut_path: str | Path | None = None
    mode: ControlMode = ControlMode.CLOSED_LOOP_2D
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    effects: tuple[Effect, ...] = ()
    temperature_bias_C: float = 0.0
    key_on_diagnostic: bool = True

    def __post_init__(self) -> None:
        if self.n_cylinders < 1:
            raise ValueError("n_cylinders must be >= 1")
        if sorted(self.firing_order) != list(range(1, self.n_cylinders + 1)):
            raise ValueError(f"firing_order {self.firing_order} must be a permutation of "
                             f"1..{self.n_cylinders}")
        if not 0.0 <= self.gas_ripple_rel < 0.1:
            raise ValueError("gas_ripple_rel must be in [0, 0.1)")
        _check_range("n_engine_rpm", self.n_engine_rpm)
        _check_range("t_inj_us", self.t_inj_us)
        if not 500.0 <= self.t_record_after_off_us <= 20000.0:
            raise ValueError("t_record_after_off_us must be in [500, 20000] us")


def _check_range(name: str, value: float) -> None:
    lo, hi = OPERATING_RANGES[name]
    if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name} = {value!r} is outside the allowed range [{lo}, {hi}]")


class Ecu:
    """Four cylinders, firing order 1-3-4-2, one plant and one
    :class:`CylinderController` (two optimisers) per cylinder, one fuzzy
    supervisor. See the module docstring; every public method's errors are
    ``ValueError`` (bad argument, names the field), ``UnsafePatternError``
    (a manual pattern outside the safe limits) or ``RuntimeError`` (not
    allowed in the safe state).

    ``strategy`` (a name of ``controller.strategies.STRATEGIES``, e.g.
    ``"nelder_mead"``) overrides ``config.channel.strategy``, the search
    strategy of all eight optimisers.
    """

    def __init__(self, config: EcuConfig | None = None, seed: int = 0,
                 strategy: str | None = None) -> None:
        cfg = config or EcuConfig()
        if strategy is not None:
            # by name, as controller.strategies.STRATEGIES (ValueError if unknown)
            cfg = replace(cfg, channel=replace(cfg.channel, strategy=strategy))
        self.config = cfg
        self.seed = int(seed)
        ss = np.random.SeedSequence(self.seed)
        s_scatter, s_ripple, s_acq = ss.spawn(3)
        self._rng_ripple = np.random.default_rng(s_ripple)
        self.n_cylinders = cfg.n_cylinders
        self.firing_order = tuple(cfg.firing_order)
        base = default_injector()
        rng_sc = np.random.default_rng(s_scatter)
        #: True plant parameters per cylinder (index = cylinder - 1; emulator only).
        self.plants: tuple[InjectorParameters, ...] = tuple(
            cfg.scatter.draw(base, rng_sc) for _ in range(self.n_cylinders))
        acq_cfg = cfg.acquisition or AcquisitionConfig(noise=cfg.noise)
        self.acquisition = Acquisition(self.n_cylinders, acq_cfg,
                                       seed=int(s_acq.generate_state(1)[0]))
        self._engine_speed = float(cfg.n_engine_rpm)
        self._t_inj_us = float(cfg.t_inj_us)
        self._u_set = cfg.initial_op.u_supply_V
        self._p_set = cfg.initial_op.p_gas_bar
        self._t_target = cfg.initial_op.coil_temp_C
        self._coil_temp = [cfg.initial_op.coil_temp_C] * self.n_cylinders
        self._check_window(self._t_inj_us, self._engine_speed)
        self._limits = self._make_limits()
        path = cfg.lut_path if cfg.lut_path is not None else default_table_path()
        table = BaseTable.load(path)
        self._mode = ControlMode(cfg.mode)
        self._safe = False
        self._safe_reason = ""
        self.controllers: tuple[CylinderController, ...] = tuple(
            CylinderController(c, table.copy(), self._limits, self._initial_measurement(c),
                               base, cfg.channel, self._mode, cfg.temperature_bias_C)
            for c in range(1, self.n_cylinders + 1))
        self.supervisor = FuzzySupervisor(cfg.supervisor, n_channels=self.n_cylinders)
        #: Per cylinder the key-on diagnostic's Eq. 14 equivalent temperature [deg C]
        #: (None: not run, or the current did not settle).
        self.key_on_temps_C: tuple[float | None, ...] = (
            self.key_on() if cfg.key_on_diagnostic else (None,) * self.n_cylinders)
        self.cycle = 0
        self.t_s = 0.0
        self._pending: list[str] = []
        self._last_status: EcuStatus | None = None

    # ----------------------------------------------------------- properties

    @property
    def cycle_period_s(self) -> float:
        """Engine cycle period [s]: two revolutions, 120 / rpm."""
        return 120.0 / self._engine_speed

    @property
    def mode(self) -> ControlMode:
        """The ECU-wide control mode."""
        return self._mode

    @property
    def strategy(self) -> str:
        """The search strategy of all optimisers, or ``"mixed"`` if they differ
        (after :meth:`set_strategy` for one cylinder or stop)."""
        names = {c.strategy(stop) for c in self.controllers for stop in ("opening", "closing")}
        return names.pop() if len(names) == 1 else "mixed"

    @property
    def in_safe_state(self) -> bool:
        """True between :meth:`enter_safe_state` and :meth:`leave_safe_state`."""
        return self._safe

    @property
    def decisions(self) -> tuple[Decision, ...]:
        """The supervisor's decision log (bounded, oldest first)."""
        return self.supervisor.log

    @property
    def n_engine_rpm(self) -> float:
        return self._engine_speed

    @property
    def t_inj_us(self) -> float:
        return self._t_inj_us

    def controller(self, cylinder: int) -> CylinderController:
        """The controller of ``cylinder`` (1-based)."""
        return self.controllers[self._index(cylinder)]

    def true_operating_point(self, cylinder: int) -> OperatingPoint:
        """The set operating point with this cylinder's true coil temperature
        (no ripple; emulator only)."""
        return OperatingPoint(self._u_set, self._p_set, self._coil_temp[self._index(cylinder)])

    def drive_pattern(self, pattern: PulsePatternUs) -> DrivePattern:
        """The plant's drive pattern for a pulse pattern [us] in this ECU's window."""
        bo = (BrakePulse(pattern.t_p_o_us * US, pattern.t_b_o_us * US)
              if pattern.t_b_o_us > 0 else None)
        bc = (BrakePulse(pattern.t_p_c_us * US, pattern.t_b_c_us * US)
              if pattern.t_b_c_us > 0 else None)
        return DrivePattern(self._t_inj_us * US, bo, bc, self.config.t_record_after_off_us * US)

    # ------------------------------------------------------------- commands

    def set_operating_point(self, cmd: OperatingPointCommand) -> None:
        """Change the (emulated) operating point; ``None`` fields stay.
        ValueError naming the field when a value is out of range (then
        nothing changes). The coil temperature is a target: see
        :class:`ThermalModel`."""
        values = {}
        for name in OPERATING_RANGES:
            v = getattr(cmd, name)
            if v is None:
                continue
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{name} = {v!r} is not a number") from None
            _check_range(name, v)
            values[name] = v
        rpm = values.get("n_engine_rpm", self._engine_speed)
        t_inj = values.get("t_inj_us", self._t_inj_us)
        self._check_window(t_inj, rpm)
        if "u_supply_V" in values:
            self._u_set = values["u_supply_V"]
        if "p_gas_bar" in values:
            self._p_set = values["p_gas_bar"]
        if "T_coil_degC" in values:
            self._t_target = values["T_coil_degC"]
        window_changed = t_inj != self._t_inj_us
        self._engine_speed, self._t_inj_us = rpm, t_inj
        if window_changed:
            self._limits = self._make_limits()
            for ctrl in self.controllers:
                ctrl.set_limits(self._limits)

    def request_reinit(self, cylinder: int | None = None, stop: str | None = None) -> None:
        """Reinitialise optimisers from the table now (reason BENCH_REQUEST):
        one cylinder (1-based) or all (None), one stop ("opening",
        "closing") or both (None)."""
        idx = self._commanded(cylinder, stop, "reinitialisation")
        for i in idx:
            self.controllers[i].reinit(ReinitReason.BENCH_REQUEST, stop)
            self.supervisor.request_reinit(i, "bench_request", t_s=self.t_s)
            self._pending.append(f"cyl{i + 1} reinit {stop or 'both'}: bench_request")

    def _commanded(self, cylinder: int | None, stop: str | None, what: str) -> list[int]:
        """The controller indices a bench command for ``cylinder`` (1-based, None =
        all) and ``stop`` selects; ValueError for a bad stop or cylinder,
        RuntimeError (``what`` refused) in the safe state."""
        if stop not in ("opening", "closing", None):
            raise ValueError(f"stop must be 'opening', 'closing' or None (got {stop!r})")
        idx = list(range(self.n_cylinders)) if cylinder is None else [self._index(cylinder)]
        if self._safe:
            raise RuntimeError(f"{what} refused in the safe state")
        return idx

    def set_strategy(self, strategy: str, cylinder: int | None = None,
                     stop: str | None = None) -> None:
        """Switch the search strategy (a name of ``controller.strategies.STRATEGIES``)
        of one cylinder (1-based) or all (None), one stop ("opening",
        "closing") or both (None) at run time: fresh optimisers of that
        kind, restarted from the table as :meth:`request_reinit` (reason
        BENCH_REQUEST; see ``CylinderController.set_strategy``). ValueError
        (nothing changed) for an unknown name, cylinder or stop;
        RuntimeError in the safe state."""
        check_strategy(strategy)
        idx = self._commanded(cylinder, stop, "strategy change")
        for i in idx:
            self.controllers[i].set_strategy(strategy, stop)
            self.supervisor.request_reinit(i, "bench_request", t_s=self.t_s)
            self._pending.append(f"cyl{i + 1} strategy {strategy} {stop or 'both'}: bench_request")

    def set_mode(self, mode: ControlMode) -> None:
        """Set the control mode of all cylinders (takes effect with the next
        cycle). RuntimeError in the safe state."""
        mode = ControlMode(mode)
        if self._safe:
            raise RuntimeError("mode change refused in the safe state")
        self._mode = mode
        for ctrl in self.controllers:
            ctrl.set_mode(mode)
        self._pending.append(f"mode {mode.name}")

    def set_manual_pattern(self, cylinder: int | None, pattern: PulsePatternUs | None) -> None:
        """Manual override of one cylinder (1-based) or all (None); ``None``
        releases it. UnsafePatternError (nothing changed) outside the safe
        limits; RuntimeError in the safe state."""
        idx = range(self.n_cylinders) if cylinder is None else [self._index(cylinder)]
        if self._safe and pattern is not None:
            raise RuntimeError("manual pattern refused in the safe state")
        if pattern is not None:
            if not isinstance(pattern, PulsePatternUs):
                raise ValueError("pattern must be a PulsePatternUs or None")
            self._limits.check(pattern)          # all or nothing
        for i in idx:
            self.controllers[i].set_manual(pattern)
        self._pending.append(f"manual {'release' if pattern is None else pattern} "
                             f"on {'all' if cylinder is None else f'cyl{cylinder}'}")

    def safe_limits_us(self, cylinder: int) -> dict:
        """The safe box per coordinate of ``cylinder`` (1-based) in us:
        ``{"t_p_o_us": (lo, hi), "t_b_o_us": ..., "t_p_c_us": ..., "t_b_c_us": ...}``."""
        return self.controllers[self._index(cylinder)].limits.as_us_dict()

    def enter_safe_state(self, reason: str) -> None:
        """Documented fallback (e.g. lost bench heartbeat): every cylinder
        fires the table's base patterns (no optimiser offsets) at its
        measured operating point, the optimisers are frozen (neither asked
        nor told, nothing is learnt), manual patterns are suspended and the
        supervisor pauses. The ECU's own measurements stay valid in a bench
        or bus fault, so the table keeps following them (a pattern frozen at
        a stale operating point would be the less safe choice after a supply
        change). Commands that would change the control (mode, reinit,
        manual pattern) raise RuntimeError until :meth:`leave_safe_state`.
        Idempotent."""
        if self._safe:
            return
        self._safe = True
        self._safe_reason = str(reason)
        for ctrl in self.controllers:
            ctrl.freeze()
        self._pending.append(f"safe state entered: {reason}")

    def leave_safe_state(self) -> None:
        """Back to the mode before: optimisers restart from the table
        (reason FAULT). Idempotent."""
        if not self._safe:
            return
        self._safe = False
        for ctrl in self.controllers:
            ctrl.unfreeze()
        self._pending.append("safe state left")

    # ----------------------------------------------------------------- step

    def step(self) -> CycleReport:
        """One engine cycle for all cylinders (see the module docstring).

        Per cylinder, in firing order: the ECU reads supply voltage and rail
        pressure just before the injection (the FPGA samples them all the
        time) and the fuzzy supervisor compares them, with the latest Eq. 14
        temperature estimate, to the operating point of the last
        reinitialisation; on a significant change the optimisers restart
        from the table BEFORE this injection, so the first event at a new
        operating point already fires the table's pattern for it. Then the
        four events run in one ``simulate_batch`` call, are sampled, and
        each controller measures and tells its optimisers.
        """
        order = [c - 1 for c in self.firing_order]
        decisions = list(self._pending)
        self._pending.clear()
        ops, p_true, p_meas = [], [], []
        for i in order:
            # clipped to +-2 % (as np.clip, without its per-call cost on a scalar)
            eps = min(max(float(self._rng_ripple.normal(0.0, self.config.gas_ripple_rel)),
                          -0.02), 0.02)
            p = self._p_set * (1.0 + eps)
            p_true.append(p)
            ops.append(OperatingPoint(self._u_set, p, self._coil_temp[i]))
            ctrl = self.controllers[i]
            u_pre = self.acquisition.read_supply_V(self._u_set)
            p_pre = self.acquisition.read_gas_pressure_bar(p)
            p_meas.append(p_pre)
            ctrl.observe_operating_point(u_pre, p_pre)
            if not self._safe:
                d = self.supervisor.update(
                    SupervisorInput.from_celsius(u_pre, p_pre, ctrl.temperature.estimate_C,
                                                 self._engine_speed), channel=i, t_s=self.t_s)
                if d.reinit:
                    ctrl.reinit(_reason(d.reason))
                    decisions.append(f"cyl{i + 1} reinit: {d.reason} (degree {d.degree:.2f}, "
                                     f"dU {d.du_V:+.2f} V, dp {d.dp_bar:+.2f} bar, "
                                     f"dT {d.dT_K:+.1f} K)")
        patterns = {i: self.controllers[i].next_pattern() for i in order}
        drive = [self.drive_pattern(patterns[i]) for i in order]
        traces = simulate_batch([self.plants[i] for i in order], ops, drive,
                                effects=self.config.effects)
        reports = []
        u_meas_all = []
        for k, i in enumerate(order):
            tr = traces[k]
            ctrl = self.controllers[i]
            event = self.acquisition.sample_event(i, tr)
            m = ctrl.measure(event, p_meas[k])
            u_meas_all.append(m.u_supply_meas_V)
            self._advance_temperature(i, tr)
            reports.append(self._report(i, patterns[i], m.w_open, m.w_close, m.coil_temp_est_C,
                                        tr))
        status = EcuStatus(mode=self._mode, u_supply_meas_V=float(np.mean(u_meas_all)),
                           p_gas_meas_bar=float(np.mean(p_meas)),
                           n_engine_rpm=self._engine_speed, t_inj_us=self._t_inj_us,
                           manual_override=tuple(c.manual is not None for c in self.controllers),
                           safe_state=self._safe)
        report = CycleReport(cycle=self.cycle, t_s=self.t_s, cylinders=tuple(reports),
                             status=status, decisions=tuple(decisions))
        self.cycle += 1
        self.t_s += self.cycle_period_s
        return report

    # -------------------------------------------------------------- helpers

    def _index(self, cylinder: int) -> int:
        if isinstance(cylinder, bool) or not isinstance(cylinder, (int, np.integer)) or \
                not 1 <= int(cylinder) <= self.n_cylinders:
            raise ValueError(f"cylinder = {cylinder!r} must be in 1..{self.n_cylinders}")
        return int(cylinder) - 1

    def _check_window(self, t_inj_us: float, rpm: float) -> None:
        period_us = 120.0 / rpm * 1e6
        if t_inj_us + self.config.t_record_after_off_us > period_us:
            raise ValueError(f"t_inj_us = {t_inj_us:.0f} us plus the "
                             f"{self.config.t_record_after_off_us:.0f} us record does not fit "
                             f"the {period_us:.0f} us cycle at {rpm:.0f} rpm")
        SafeLimits.from_window(t_inj_us * US, self.config.t_record_after_off_us * US)

    def _make_limits(self) -> SafeLimits:
        return SafeLimits.from_window(self._t_inj_us * US, self.config.t_record_after_off_us * US)

    def key_on(self) -> tuple[float | None, ...]:
        """Key-on coil diagnostic (run by the constructor unless
        ``EcuConfig.key_on_diagnostic`` is False): every coil is driven by
        the sense stage alone for ``KEY_ON_PULSE_S`` (a ~80 mA current, far
        below pull-in, so no needle moves and no gas flows), recorded
        through the acquisition, and each controller takes its coil's
        resistance from the settled voltage and current
        (:meth:`CylinderController.key_on`). Returns the equivalent
        temperatures [deg C] per cylinder (None where the current did not
        settle). Measured on seed 0's injectors: within 1-3 K of the Eq. 14
        estimate of the first injection, against up to 25 K between a coil's
        temperature sensor and its resistance (the +-10 % scatter)."""
        ops = [OperatingPoint(self._u_set, self._p_set, self._coil_temp[i])
               for i in range(self.n_cylinders)]
        traces = key_on_traces(self.plants, ops, self.config.effects)
        return tuple(self.controllers[i].key_on(self.acquisition.sample_event(i, tr))
                     for i, tr in enumerate(traces))

    def _initial_measurement(self, cylinder: int) -> tuple[float, float, float]:
        """What the ECU reads before the first event: supply, rail pressure
        and the coil's temperature sensor (the Eq. 14 estimate needs an
        event)."""
        i = cylinder - 1
        return (self.acquisition.read_supply_V(self._u_set),
                self.acquisition.read_gas_pressure_bar(self._p_set),
                self.acquisition.read_coil_temperature_C(i, self._coil_temp[i]))

    def _advance_temperature(self, i: int, trace: Trace) -> None:
        th = self.config.thermal
        dt = self.cycle_period_s
        if th.mode == "ramp":
            step = th.ramp_K_per_s * dt
            d = self._t_target - self._coil_temp[i]
            self._coil_temp[i] += math.copysign(min(abs(d), step), d)
        else:
            r = trace.resistance_ohm
            energy = float(np.trapezoid(r * trace.i_coil_A ** 2, trace.t_s))
            t_ss = self._t_target + th.r_th_K_per_W * energy / dt
            self._coil_temp[i] += (t_ss - self._coil_temp[i]) * (1.0 - math.exp(-dt / th.tau_s))

    def _report(self, i: int, pattern: PulsePatternUs, w_open: float, w_close: float,
                t_est: float, tr: Trace) -> CylinderReport:
        ctrl = self.controllers[i]
        true = tr.summary(ctrl.config.window)
        return CylinderReport(
            cylinder=i + 1, pattern=pattern, w_open=float(w_open), w_close=float(w_close),
            w_open_true=true.w_pole, w_close_true=true.w_seat,
            iter_open=ctrl.iteration("opening"), iter_close=ctrl.iteration("closing"),
            state_open=ctrl.state("opening"), state_close=ctrl.state("closing"),
            reinit_reason_open=ctrl.reinit_reason("opening"),
            reinit_reason_close=ctrl.reinit_reason("closing"),
            coil_temp_est_C=float(t_est),
            impact_velocity_open_m_s=true.v_impact_pole_m_s,
            impact_velocity_close_m_s=true.v_impact_seat_m_s,
            rebound_open_m=true.rebound_pole_m, rebound_close_m=true.rebound_seat_m,
            coil_temp_true_C=float(tr.operating_point.coil_temp_C))


def key_on_traces(plants: Sequence[InjectorParameters], ops: Sequence[OperatingPoint],
                  effects: Sequence[Effect] = ()) -> list[Trace]:
    """The key-on diagnostic's events (:meth:`Ecu.key_on`): each coil driven
    by the sense stage alone for ``KEY_ON_PULSE_S``, recorded
    ``KEY_ON_TAIL_S`` beyond (one plant per operating point)."""
    n = len(ops)
    pat = DrivePattern(KEY_ON_PULSE_S, None, None, KEY_ON_TAIL_S)
    # The sense stage on from t = 0 to the end: a recorded 0 V with its mask set.
    return simulate_batch_driven(list(plants), list(ops), [pat] * n,
                                 [(np.zeros(1), np.zeros(1))] * n, effects=tuple(effects),
                                 sense_intervals=[np.ones(1, dtype=bool)] * n)


def warm_up(config: EcuConfig | None = None) -> float:
    """Compile the plant's integrator and the controller's kernels (numba;
    cached on disk after the first run) by stepping a throwaway :class:`Ecu`
    once; returns the seconds it took. Call it before a bus goes live: on a cold cache the first engine
    cycle takes several seconds, and a node blocked that long looks like an
    ECU that does not answer. (A strategy's slow imports are not done here:
    the CAN node loads them in the background when a bench asks for the
    strategy, ``controller.strategies.libraries_ready``.)"""
    t0 = time.monotonic()
    Ecu(config).step()
    return time.monotonic() - t0


def _reason(name: str) -> ReinitReason:
    try:
        return ReinitReason[name.upper()]
    except KeyError:
        return ReinitReason.FAULT

