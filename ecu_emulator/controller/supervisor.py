"""Fuzzy supervisor: decides when the optimisers must be re-initialised.

Paper section 5.2: "This iterative optimization algorithm is interrupted by a
fuzzy decision algorithm with feed-forward control which is running in a
concurrent process whenever the operating point of the injector changes.
After the interruption the optimization algorithm returns to the
preinitialization step." The paper gives no rule base; this module is the
engineering version of that sentence.

Inputs are the CHANGES of the measured operating point since the last
(re)initialisation of a channel (one channel = one injector; its opening and
closing optimisers are re-initialised together):

* ``|dU|`` supply voltage [V] (force ~ i^2, i ~ U/R),
* ``|dp|`` gas pressure [bar] (gas force, Eq. 11),
* ``|dT|`` estimated coil temperature [K] (coil resistance, Eq. 14),
* ``|dn|`` engine speed [rpm] (optional; moves the injection window).

Each input has three terms SMALL, MEDIUM, LARGE forming a Ruspini partition
(memberships sum to one; SMALL and LARGE are shoulders, MEDIUM a triangle).
Rules (AND = min, OR = max, one singleton per consequent, aggregation max):

* IF any of |dU|, |dp|, |dT|, |dn| is LARGE THEN REINIT
* IF two of |dU|, |dp|, |dT| are MEDIUM THEN REINIT
  (e.g. IF |dU| MEDIUM AND |dT| MEDIUM: both move the coil current)
* IF one input is MEDIUM THEN WATCH
* IF all inputs are SMALL THEN KEEP

Defuzzification: weighted average of the singletons KEEP = 0, WATCH = 0.4,
REINIT = 1 (a zero-order Sugeno / height method), giving the "reinitialise
degree" in [0, 1]; re-initialise when it exceeds ``threshold`` (0.5). With
the default terms a single input re-initialises at ~1.17 x its MEDIUM peak.

After a re-initialisation the channel's reference operating point is the
current one, so a slow drift (warm-up) re-initialises every time its
accumulated change crosses the threshold. All state lives in the object.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any

__all__ = (
    "Decision", "FuzzySupervisor", "Ruspini3", "SupervisorConfig", "SupervisorInput",
    "Variable", "trapezoid",
)

KELVIN_OFFSET = 273.15


class Variable(str, Enum):
    """Supervised inputs; the value is the reason string of a decision."""

    SUPPLY_VOLTAGE = "supply_voltage"
    GAS_PRESSURE = "gas_pressure"
    COIL_TEMPERATURE = "coil_temperature"
    ENGINE_SPEED = "engine_speed"


#: The configuration's term set and the input's field of each variable
#: (attribute names: a dict built per call cost more than the inference).
_TERM_FIELD = {Variable.SUPPLY_VOLTAGE: "supply_voltage_V",
               Variable.GAS_PRESSURE: "gas_pressure_bar",
               Variable.COIL_TEMPERATURE: "coil_temperature_K",
               Variable.ENGINE_SPEED: "engine_speed_rpm"}
_INPUT_FIELD = {Variable.SUPPLY_VOLTAGE: "u_supply_V", Variable.GAS_PRESSURE: "p_gas_bar",
                Variable.COIL_TEMPERATURE: "coil_temp_K",
                Variable.ENGINE_SPEED: "engine_speed_rpm"}


def trapezoid(x: float, a: float, b: float, c: float, d: float) -> float:
    """Trapezoidal membership: 0 below a, rising to 1 at b, 1 up to c,
    falling to 0 at d. ``a == b`` or ``c == d`` give vertical edges,
    ``b == c`` a triangle, ``a = b = -inf`` / ``c = d = inf`` shoulders."""
    if x < a or x > d:
        return 0.0
    if x < b:
        return (x - a) / (b - a)
    if x <= c:
        return 1.0
    if x < d:
        return (d - x) / (d - c)
    return 1.0 if math.isinf(d) else 0.0


@dataclass(frozen=True)
class Ruspini3:
    """SMALL / MEDIUM / LARGE over a non-negative change |dx|, from three
    breakpoints ``x1 < x2 < x3`` in the variable's unit: SMALL is 1 up to x1
    and 0 from x2; MEDIUM rises from x1 to its peak x2 and falls to 0 at x3;
    LARGE rises from x2 to 1 at x3."""

    x1: float
    x2: float
    x3: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.x1 < self.x2 < self.x3:
            raise ValueError(f"need 0 <= x1 < x2 < x3, got {self.x1}, {self.x2}, {self.x3}")

    def small(self, x: float) -> float:
        return trapezoid(x, -math.inf, -math.inf, self.x1, self.x2)

    def medium(self, x: float) -> float:
        return trapezoid(x, self.x1, self.x2, self.x2, self.x3)

    def large(self, x: float) -> float:
        return trapezoid(x, self.x2, self.x3, math.inf, math.inf)


@dataclass(frozen=True)
class SupervisorConfig:
    """Membership functions, rule outputs and logging of the supervisor.

    Sources (the paper gives only the idea; the numbers are engineering
    assumptions, to be tuned on the bench):

    * ``supply_voltage_V`` = (0.5, 1.0, 2.0) V: a running vehicle net ripples
      by some 0.3 V; 1 V at 13.5 V is ~7 % coil current, ~15 % magnetic
      force (F ~ Phi^2, Eq. 10).
    * ``gas_pressure_bar`` = (0.25, 0.5, 1.0) bar: the rail is regulated to
      within 2 % of the 8 bar set point (paper section 2.2), i.e. +-0.16
      bar stays SMALL; 1 bar moves the gas force by 0.82 N (Eq. 11).
    * ``coil_temperature_K`` = (5, 15, 30) K: copper +0.39 %/K, so 15 K is
      ~6 % coil resistance (Eq. 14 observer).
    * ``engine_speed_rpm`` = (300, 800, 1500) rpm: assumption; speed moves
      the injection window (the optimiser's bounds), not the needle physics.
    * ``keep``/``watch``/``reinit`` singletons (0, 0.4, 1) and ``threshold``
      0.5: one MEDIUM input alone keeps (0.4), two MEDIUM or one LARGE
      re-initialise.
    * ``smoothing`` [1]: EWMA weight of the new sample on the inputs
      (1 = no filtering; the ECU already averages over the cycle).
    * ``log_length``/``reinit_log_length``: bounded logs (every decision /
      re-initialisations only).
    """

    supply_voltage_V: Ruspini3 = Ruspini3(0.5, 1.0, 2.0)
    gas_pressure_bar: Ruspini3 = Ruspini3(0.25, 0.5, 1.0)
    coil_temperature_K: Ruspini3 = Ruspini3(5.0, 15.0, 30.0)
    engine_speed_rpm: Ruspini3 = Ruspini3(300.0, 800.0, 1500.0)
    keep: float = 0.0
    watch: float = 0.4
    reinit: float = 1.0
    threshold: float = 0.5
    smoothing: float = 1.0
    log_length: int = 1000
    reinit_log_length: int = 200

    def __post_init__(self) -> None:
        if not 0.0 <= self.keep < self.threshold < self.reinit <= 1.0:
            raise ValueError("need 0 <= keep < threshold < reinit <= 1")
        if not self.keep <= self.watch <= self.reinit:
            raise ValueError("need keep <= watch <= reinit")
        if not 0.0 < self.smoothing <= 1.0:
            raise ValueError("smoothing must be in (0, 1]")
        if self.log_length < 1 or self.reinit_log_length < 1:
            raise ValueError("log lengths must be >= 1")

    def terms(self, v: Variable) -> Ruspini3:
        """Term set of one variable."""
        return getattr(self, _TERM_FIELD[v])


@dataclass(frozen=True)
class SupervisorInput:
    """Measured operating point of one channel as the ECU sees it.

    ``coil_temp_K`` is the observer's estimate (Eq. 14); ``engine_speed_rpm``
    may be None (not supervised)."""

    u_supply_V: float
    p_gas_bar: float
    coil_temp_K: float
    engine_speed_rpm: float | None = None

    @classmethod
    def from_celsius(cls, u_supply_V: float, p_gas_bar: float, coil_temp_C: float,
                     engine_speed_rpm: float | None = None) -> "SupervisorInput":
        """Build from a coil temperature in deg C."""
        return cls(u_supply_V, p_gas_bar, coil_temp_C + KELVIN_OFFSET, engine_speed_rpm)

    @classmethod
    def coerce(cls, op: Any) -> "SupervisorInput":
        """Accept a SupervisorInput or any object with ``u_supply_V``,
        ``p_gas_bar`` and ``coil_temp_K`` or ``coil_temp_C`` (e.g. the
        plant's OperatingPoint), and optionally ``engine_speed_rpm``."""
        if isinstance(op, cls):
            return op
        if hasattr(op, "coil_temp_K"):
            T = float(op.coil_temp_K)
        elif hasattr(op, "coil_temp_C"):
            T = float(op.coil_temp_C) + KELVIN_OFFSET
        else:
            raise TypeError(f"{type(op).__name__} has no coil_temp_K or coil_temp_C")
        n = getattr(op, "engine_speed_rpm", None)
        return cls(float(op.u_supply_V), float(op.p_gas_bar), T,
                   None if n is None else float(n))

    def value(self, v: Variable) -> float | None:
        return getattr(self, _INPUT_FIELD[v])


@dataclass(frozen=True)
class Decision:
    """One supervisor decision for one channel.

    ``reason``: the dominant variable's name (``supply_voltage``,
    ``gas_pressure``, ``coil_temperature``, ``engine_speed``) when it
    re-initialises, the external reason for a request (``bench_request``),
    ``"startup"`` for the first sample of a channel and ``"none"`` when it
    keeps. These are the names of the DBC value table ReinitReason, so
    ``ReinitReason[decision.reason.upper()]`` maps a decision to the bus.
    ``dominant`` is the variable contributing most, also when keeping
    (``"none"`` when nothing changed). Deltas are signed changes since the
    reference [V, bar, K, rpm]. ``degree`` is the defuzzified reinitialise degree in [0, 1];
    ``strengths`` the aggregated rule strengths (keep, watch, reinit).
    """

    seq: int
    channel: int
    reinit: bool
    reason: str
    degree: float
    dominant: str
    du_V: float
    dp_bar: float
    dT_K: float
    dn_rpm: float | None
    strengths: tuple[float, float, float]
    cycles_since_reinit: int
    t_s: float | None = None

    def as_dict(self) -> dict:
        """Plain dict, e.g. for JSON reports and CAN diagnostics."""
        return {f: getattr(self, f) for f in self.__dataclass_fields__}


@dataclass
class _Channel:
    reference: SupervisorInput | None = None
    filtered: SupervisorInput | None = None
    cycles: int = 0


_ORDER = {v: k for k, v in enumerate(Variable)}
_PAIRS = ((Variable.SUPPLY_VOLTAGE, Variable.COIL_TEMPERATURE),
          (Variable.SUPPLY_VOLTAGE, Variable.GAS_PRESSURE),
          (Variable.GAS_PRESSURE, Variable.COIL_TEMPERATURE))


class FuzzySupervisor:
    """Per-channel fuzzy re-initialisation decision (see module docstring).

    Parameters
    ----------
    config : :class:`SupervisorConfig`.
    n_channels : number of supervised channels (injectors), >= 1.

    ``update(op, channel)`` once per engine cycle and channel returns a
    :class:`Decision`; when ``decision.reinit`` the caller re-initialises
    that channel's optimisers (pre-initialisation from the look-up table at
    ``op``). The first sample of a channel sets its reference and returns a
    re-initialising decision with reason ``"startup"`` (start from the table
    at the real operating point). Every decision is kept in :attr:`log` (bounded), the
    re-initialisations also in :attr:`reinit_log`.
    """

    def __init__(self, config: SupervisorConfig | None = None, n_channels: int = 1) -> None:
        if n_channels < 1:
            raise ValueError("n_channels must be >= 1")
        self._cfg = config if config is not None else SupervisorConfig()
        self._channels = [_Channel() for _ in range(n_channels)]
        self._log: deque[Decision] = deque(maxlen=self._cfg.log_length)
        self._reinit_log: deque[Decision] = deque(maxlen=self._cfg.reinit_log_length)
        self._seq = 0

    @property
    def config(self) -> SupervisorConfig:
        return self._cfg

    @property
    def n_channels(self) -> int:
        return len(self._channels)

    @property
    def log(self) -> tuple[Decision, ...]:
        """Every decision, oldest first (the last ``log_length``)."""
        return tuple(self._log)

    @property
    def reinit_log(self) -> tuple[Decision, ...]:
        """Re-initialising decisions only, oldest first."""
        return tuple(self._reinit_log)

    def reference(self, channel: int = 0) -> SupervisorInput | None:
        """Operating point of the channel's last (re)initialisation."""
        return self._ch(channel).reference

    # -------------------------------------------------------------- public

    def evaluate(self, deltas: dict[Variable, float | None]
                 ) -> tuple[float, str, tuple[float, float, float]]:
        """Pure fuzzy inference on absolute changes (None = not supervised).

        Returns ``(degree, dominant, (keep, watch, reinit))``.
        """
        cfg = self._cfg
        S, M, L, sev = {}, {}, {}, {}
        for v, d in deltas.items():
            t = cfg.terms(v)
            if d is None or not math.isfinite(d):
                S[v], M[v], L[v], sev[v] = 1.0, 0.0, 0.0, 0.0
                continue
            x = abs(d)
            S[v], M[v], L[v] = t.small(x), t.medium(x), t.large(x)
            sev[v] = x / t.x3
        # Rule base (min/max inference), remembering which rule won REINIT.
        reinit = 0.0
        reinit_vars: tuple[Variable, ...] = ()
        for v in deltas:
            if L[v] > reinit:
                reinit, reinit_vars = L[v], (v,)
        for a, b in _PAIRS:
            if a in deltas and b in deltas:
                w = min(M[a], M[b])
                if w > reinit:
                    reinit, reinit_vars = w, (a, b)
        watch = max((M[v] for v in deltas), default=0.0)
        keep = min((S[v] for v in deltas), default=1.0)
        total = keep + watch + reinit
        degree = 0.0 if total <= 0 else (keep * cfg.keep + watch * cfg.watch +
                                         reinit * cfg.reinit) / total
        pool = reinit_vars if (degree > cfg.threshold and reinit_vars) else tuple(deltas)
        dominant = max(pool, key=lambda v: (sev[v], -_ORDER[v]))
        name = dominant.value if sev[dominant] > 0 else "none"
        return degree, name, (keep, watch, reinit)

    def update(self, op: Any, channel: int = 0, t_s: float | None = None) -> Decision:
        """Feed one measured operating point of ``channel`` (a
        :class:`SupervisorInput` or any object with ``u_supply_V``,
        ``p_gas_bar``, ``coil_temp_K``/``coil_temp_C`` [, ``engine_speed_rpm``]);
        ``t_s`` is an optional time stamp [s] for the log."""
        ch = self._ch(channel)
        x = self._filter(ch, SupervisorInput.coerce(op))
        if ch.reference is None:
            ch.reference = x
            ch.cycles = 0
            return self._record(channel, True, "startup", 1.0, "none", x, x, (0.0, 0.0, 1.0), t_s)
        ref = ch.reference
        deltas = self._deltas(x, ref)
        degree, dominant, strengths = self.evaluate(deltas)
        ch.cycles += 1
        if degree > self._cfg.threshold:
            d = self._record(channel, True, dominant, degree, dominant, x, ref, strengths, t_s)
            ch.reference = x
            ch.cycles = 0
            return d
        return self._record(channel, False, "none", degree, dominant, x, ref, strengths, t_s)

    def request_reinit(self, channel: int | None = None, reason: str = "bench_request",
                       t_s: float | None = None) -> tuple[Decision, ...]:
        """External re-initialisation (bench tool, diagnostics): returns and
        records one re-initialising decision per channel (all channels when
        ``channel`` is None); each reference becomes the channel's latest
        operating point."""
        chans = range(len(self._channels)) if channel is None else [channel]
        out = []
        for c in chans:
            ch = self._ch(c)
            x = ch.filtered if ch.filtered is not None else ch.reference
            ref = ch.reference if ch.reference is not None else x
            if x is None or ref is None:
                d = Decision(self._next_seq(), c, True, reason, 1.0, "none", 0.0, 0.0, 0.0,
                             None, (0.0, 0.0, 1.0), ch.cycles, t_s)
                self._log.append(d)
                self._reinit_log.append(d)
            else:
                d = self._record(c, True, reason, 1.0, "none", x, ref, (0.0, 0.0, 1.0), t_s)
            ch.reference = x
            ch.cycles = 0
            out.append(d)
        return tuple(out)

    def reset(self) -> None:
        """Forget references and logs (e.g. engine restart)."""
        self._channels = [_Channel() for _ in self._channels]
        self._log.clear()
        self._reinit_log.clear()

    # ------------------------------------------------------------- helpers

    def _ch(self, channel: int) -> _Channel:
        if not 0 <= channel < len(self._channels):
            raise IndexError(f"channel {channel} outside 0..{len(self._channels) - 1}")
        return self._channels[channel]

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _filter(self, ch: _Channel, x: SupervisorInput) -> SupervisorInput:
        a = self._cfg.smoothing
        f = ch.filtered
        if f is None or a >= 1.0:
            ch.filtered = x
            return x

        def mix(new: float, old: float | None) -> float:
            return new if old is None else a * new + (1.0 - a) * old

        n = x.engine_speed_rpm
        ch.filtered = SupervisorInput(mix(x.u_supply_V, f.u_supply_V),
                                      mix(x.p_gas_bar, f.p_gas_bar),
                                      mix(x.coil_temp_K, f.coil_temp_K),
                                      None if n is None else mix(n, f.engine_speed_rpm))
        return ch.filtered

    @staticmethod
    def _deltas(x: SupervisorInput, ref: SupervisorInput) -> dict[Variable, float | None]:
        """Signed change of every variable since ``ref``, in ``Variable``
        order; None where either side does not supervise it (the engine
        speed). Written out: it runs per cylinder and cycle, and a loop over
        the enum with ``getattr`` cost more than the inference."""
        return {Variable.SUPPLY_VOLTAGE: x.u_supply_V - ref.u_supply_V,
                Variable.GAS_PRESSURE: x.p_gas_bar - ref.p_gas_bar,
                Variable.COIL_TEMPERATURE: x.coil_temp_K - ref.coil_temp_K,
                Variable.ENGINE_SPEED: FuzzySupervisor._speed_delta(x, ref)}

    @staticmethod
    def _speed_delta(x: SupervisorInput, ref: SupervisorInput) -> float | None:
        """Engine-speed change [rpm]; None unless both sides have a speed."""
        n, n_ref = x.engine_speed_rpm, ref.engine_speed_rpm
        return None if n is None or n_ref is None else n - n_ref

    def _record(self, channel: int, reinit: bool, reason: str, degree: float, dominant: str,
                x: SupervisorInput, ref: SupervisorInput,
                strengths: tuple[float, float, float], t_s: float | None) -> Decision:
        d = Decision(seq=self._next_seq(), channel=channel, reinit=reinit, reason=reason,
                     degree=float(degree), dominant=dominant,
                     du_V=x.u_supply_V - ref.u_supply_V, dp_bar=x.p_gas_bar - ref.p_gas_bar,
                     dT_K=x.coil_temp_K - ref.coil_temp_K, dn_rpm=self._speed_delta(x, ref),
                     strengths=(float(strengths[0]), float(strengths[1]), float(strengths[2])),
                     cycles_since_reinit=self._channels[channel].cycles, t_s=t_s)
        self._log.append(d)
        if reinit:
            self._reinit_log.append(d)
        return d
