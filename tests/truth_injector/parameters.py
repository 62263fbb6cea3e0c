"""Parameters of the truth injector: frozen dataclasses, SI units unless named.

Independent of ``ecu_emulator`` by design (nothing is imported from it): the
truth must not share the structure, laws or parameter ranges of the model
that is fitted to it.

Conventions: lift ``x`` is 0 at the seat and ``stroke_m`` at the pole; the
magnetic force pulls toward the pole (+x); spring, preload and gas force push
toward the seat.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

MU0 = 4e-7 * math.pi  #: vacuum permeability [H/m]
ALPHA_CU_PER_K = 3.93e-3  #: temperature coefficient of copper resistance [1/K]


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{owner}.{name} = {value!r} must be finite and > 0")


def _non_negative(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{owner}.{name} = {value!r} must be finite and >= 0")


@dataclass(frozen=True)
class Steel:
    """Froehlich-Kennelly B-H law ``B = H / (a + b |H|) + mu0 H``.

    ``a = 1 / (mu0 (mu_r_initial - 1))`` sets the initial slope, ``b = 1 /
    b_sat_T`` the saturation polarisation: ``B - mu0 H`` tends to ``b_sat_T``.
    Chosen because it is not the arctan law of the fitted model and its
    inverse is closed-form (a quadratic).
    """

    mu_r_initial: float = 1500.0
    b_sat_T: float = 1.7

    def __post_init__(self) -> None:
        _positive("steel", b_sat_T=self.b_sat_T)
        if not self.mu_r_initial > 1.0:
            raise ValueError(f"steel.mu_r_initial = {self.mu_r_initial!r} must be > 1")

    @property
    def a(self) -> float:
        return 1.0 / (MU0 * (self.mu_r_initial - 1.0))

    @property
    def b(self) -> float:
        return 1.0 / self.b_sat_T


@dataclass(frozen=True)
class Magnetics:
    """Magnetic circuit: iron path, a fixed parasitic gap and the working gap.

    The working gap is ``g = g_residual_m + stroke - x`` over ``a_pole_m2``;
    the parasitic gap ``g_parasitic_m`` (radial gap at the armature guide)
    lies over the iron cross-section ``a_iron_m2`` and does not change with x.
    """

    n_turns: float = 250.0
    a_pole_m2: float = 30e-6
    a_iron_m2: float = 36e-6
    l_iron_m: float = 0.04
    g_residual_m: float = 40e-6
    g_parasitic_m: float = 20e-6
    steel: Steel = field(default_factory=Steel)

    def __post_init__(self) -> None:
        _positive("magnetics", n_turns=self.n_turns, a_pole_m2=self.a_pole_m2, a_iron_m2=self.a_iron_m2,
                  l_iron_m=self.l_iron_m, g_residual_m=self.g_residual_m)
        _non_negative("magnetics", g_parasitic_m=self.g_parasitic_m)


@dataclass(frozen=True)
class Mechanics:
    """Needle: mass, spring with preload, gas force, damping, stops.

    Impacts at the seat and the pole follow ``v_after = -e v_before``; a
    rebound slower than ``v_rest_m_s`` that the net force pushes back ends in
    rest at that stop, until the net force points away from it.
    """

    stroke_m: float = 0.25e-3
    mass_kg: float = 4e-3
    k_spring_N_per_m: float = 8e3
    preload_N: float = 5.0
    k_gas_N_per_bar: float = 0.6
    damping_Ns_per_m: float = 1.0
    e_seat: float = 0.5
    e_pole: float = 0.4
    v_rest_m_s: float = 0.01

    def __post_init__(self) -> None:
        _positive("mechanics", stroke_m=self.stroke_m, mass_kg=self.mass_kg, v_rest_m_s=self.v_rest_m_s)
        _non_negative("mechanics", k_spring_N_per_m=self.k_spring_N_per_m, preload_N=self.preload_N,
                      k_gas_N_per_bar=self.k_gas_N_per_bar, damping_Ns_per_m=self.damping_Ns_per_m)
        for name in ("e_seat", "e_pole"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"mechanics.{name} = {value!r} must be in [0, 1)")


@dataclass(frozen=True)
class Coil:
    """Copper coil: ``R(T) = r20_ohm (1 + alpha (T - 20 degC))``."""

    r20_ohm: float = 4.5
    alpha_per_K: float = ALPHA_CU_PER_K

    def __post_init__(self) -> None:
        _positive("coil", r20_ohm=self.r20_ohm)
        _non_negative("coil", alpha_per_K=self.alpha_per_K)

    def resistance_ohm(self, temp_C: float) -> float:
        return self.r20_ohm * (1.0 + self.alpha_per_K * (temp_C - 20.0))


@dataclass(frozen=True)
class PowerStage:
    """The driver as a voltage source with an internal resistance per state.

    - supply (drive 1): ``u = u_supply - r_switch_ohm i``;
    - sense (drive 2, only with ``sense_stage``): ``u = u_sense_V - r_sense_ohm i``;
    - off (drive 0): ``u = -r_off_ohm i`` (the off-state resistance of the driver);
    in every state the terminal voltage is limited to ``+-u_clamp_V`` (Zener
    clamp), which is what takes the current down on switch-off.
    """

    u_clamp_V: float = 45.0
    r_switch_ohm: float = 0.1
    r_off_ohm: float = 1000.0
    sense_stage: bool = False
    u_sense_V: float = 10.0
    r_sense_ohm: float = 250.0

    def __post_init__(self) -> None:
        _positive("power_stage", u_clamp_V=self.u_clamp_V, r_off_ohm=self.r_off_ohm, r_sense_ohm=self.r_sense_ohm)
        _non_negative("power_stage", r_switch_ohm=self.r_switch_ohm, u_sense_V=self.u_sense_V)


@dataclass(frozen=True)
class Effects:
    """Optional physics, each off at 0 and growing with its knob.

    - ``eddy_conductance_S``: a shorted one-turn secondary of conductance G
      on the iron flux (eddy currents): it adds the MMF ``G dphi/dt``.
    - ``adhesion_N``: extra holding force at the pole, ``F_a exp(-(stroke -
      x) / adhesion_range_m)`` toward the pole (residual magnetism, squeeze
      film).
    - ``gas_lift_fraction``: the gas force falls with lift, ``k_gas p (1 -
      c x / stroke)`` (the pressure across the seat drops as it opens).
    - ``hysteresis_A_per_m``: rate-independent hysteresis: a play operator of
      width ``hysteresis_play_T`` on B adds ``H_c (B - play) / width`` to H.
    - ``leakage_fraction``: a linear leakage path across the working gap
      whose permeance is this fraction of the gap's at full gap; its flux
      does not pull the needle.
    - ``pole_stop_k_N_per_m`` (outside the fitted library): an elastic pole
      stop, a spring-damper contact instead of an instant impact; 0 = rigid.
      ``pole_stop_zeta`` is the contact damping ratio.
    """

    eddy_conductance_S: float = 0.0
    adhesion_N: float = 0.0
    adhesion_range_m: float = 3e-6
    gas_lift_fraction: float = 0.0
    hysteresis_A_per_m: float = 0.0
    hysteresis_play_T: float = 0.1
    leakage_fraction: float = 0.0
    pole_stop_k_N_per_m: float = 0.0
    pole_stop_zeta: float = 0.25

    def __post_init__(self) -> None:
        _non_negative("effects", **{f.name: getattr(self, f.name) for f in fields(self)})
        _positive("effects", adhesion_range_m=self.adhesion_range_m, hysteresis_play_T=self.hysteresis_play_T)
        if self.gas_lift_fraction >= 1.0:
            raise ValueError(f"effects.gas_lift_fraction = {self.gas_lift_fraction!r} must be < 1")

    def active(self) -> tuple[str, ...]:
        """Names of the effects that are switched on."""
        return tuple(name for name, knob in EFFECT_KNOBS.items() if getattr(self, knob) > 0)


#: Effect name -> the field of :class:`Effects` that sets its strength.
EFFECT_KNOBS: dict[str, str] = {
    "eddy_current": "eddy_conductance_S",
    "stop_adhesion": "adhesion_N",
    "lift_dependent_gas_force": "gas_lift_fraction",
    "hysteresis": "hysteresis_A_per_m",
    "flux_leakage": "leakage_fraction",
    "elastic_pole_stop": "pole_stop_k_N_per_m",
}
#: Effects the project's candidate library knows (the others are "outside").
LIBRARY_EFFECTS: tuple[str, ...] = ("eddy_current", "stop_adhesion", "lift_dependent_gas_force",
                                    "hysteresis", "flux_leakage")


@dataclass(frozen=True)
class TruthInjector:
    """One injector of the truth family."""

    magnetics: Magnetics = field(default_factory=Magnetics)
    mechanics: Mechanics = field(default_factory=Mechanics)
    coil: Coil = field(default_factory=Coil)
    power_stage: PowerStage = field(default_factory=PowerStage)
    effects: Effects = field(default_factory=Effects)
    seed: int | None = None

    def with_effect(self, name: str, value: float) -> "TruthInjector":
        """A copy with effect ``name`` (a key of :data:`EFFECT_KNOBS`) at knob ``value``."""
        if name not in EFFECT_KNOBS:
            raise ValueError(f"unknown effect {name!r}; known: {', '.join(EFFECT_KNOBS)}")
        return replace(self, effects=replace(self.effects, **{EFFECT_KNOBS[name]: float(value)}))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TruthInjector":
        mag = dict(data["magnetics"])
        mag["steel"] = Steel(**mag["steel"])
        return cls(magnetics=Magnetics(**mag), mechanics=Mechanics(**data["mechanics"]),
                   coil=Coil(**data["coil"]), power_stage=PowerStage(**data["power_stage"]),
                   effects=Effects(**data["effects"]), seed=data.get("seed"))


@dataclass(frozen=True)
class EventSpec:
    """Drive pattern and operating point of one event.

    Time 0 is the switch-on edge of the main pulse, which lasts ``t_inj_s``.
    The opening brake switches the supply off for ``t_b_open_s`` from
    ``t_p_open_s``; the closing brake switches it on for ``t_b_close_s`` from
    ``t_p_close_s`` after the pulse end (paper, section 4.2). A width of 0
    means no brake. The record ends ``t_after_s`` after the pulse end.
    """

    t_inj_s: float = 3.5e-3
    t_after_s: float = 4.0e-3
    t_p_open_s: float = 0.0
    t_b_open_s: float = 0.0
    t_p_close_s: float = 0.0
    t_b_close_s: float = 0.0
    u_supply_V: float = 12.0
    temp_C: float = 40.0
    p_gas_bar: float = 8.0

    def __post_init__(self) -> None:
        _positive("event", t_inj_s=self.t_inj_s, t_after_s=self.t_after_s, u_supply_V=self.u_supply_V)
        _non_negative("event", t_p_open_s=self.t_p_open_s, t_b_open_s=self.t_b_open_s,
                      t_p_close_s=self.t_p_close_s, t_b_close_s=self.t_b_close_s, p_gas_bar=self.p_gas_bar)
        if self.t_b_open_s > 0 and self.t_p_open_s + self.t_b_open_s >= self.t_inj_s:
            raise ValueError("event: the opening brake must end before the main pulse")
        if self.t_b_close_s > 0 and self.t_p_close_s + self.t_b_close_s >= self.t_after_s:
            raise ValueError("event: the closing brake must end inside the record")

    @property
    def t_end_s(self) -> float:
        return self.t_inj_s + self.t_after_s

    def edges(self, sense_stage: bool) -> list[tuple[float, int]]:
        """(time, drive state from then on) pairs; drive as in the file format."""
        off = 2 if sense_stage else 0
        out = [(0.0, 1)]
        if self.t_b_open_s > 0:
            out += [(self.t_p_open_s, off), (self.t_p_open_s + self.t_b_open_s, 1)]
        out.append((self.t_inj_s, off))
        if self.t_b_close_s > 0:
            t0 = self.t_inj_s + self.t_p_close_s
            out += [(t0, 1), (t0 + self.t_b_close_s, off)]
        merged: list[tuple[float, int]] = []
        for t, s in out:  # a brake at 0 coincides with an edge: the later state wins
            if merged and t <= merged[-1][0]:
                merged[-1] = (merged[-1][0], s)
            else:
                merged.append((t, s))
        return merged
