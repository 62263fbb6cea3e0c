"""Parameters of the injector plant: one dataclass per subsystem.

Every value carries its unit in the name (where not SI) and its source in
the docstring: the paper, a datasheet or service figure, or a stated
assumption. ``default_injector()`` is the one default parameter set; it
reproduces the paper qualitatively at its Fig. 5 operating point
(9.3 bar, 12 V, 5.3 ohm hot coil).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .materials import BHCurve, saturating_curve

#: Copper's inferred zero-resistance temperature [deg C]: R is proportional to (234.5 + T).
COPPER_T0_C = 234.5


def _check(name: str, value: float, lo: float, hi: float, lo_open: bool = False,
           hi_open: bool = False) -> None:
    """Raise ValueError naming ``name`` unless lo (<|<=) value (<|<=) hi."""
    ok_lo = value > lo if lo_open else value >= lo
    ok_hi = value < hi if hi_open else value <= hi
    if not (ok_lo and ok_hi) or value != value:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        raise ValueError(f"{name} = {value!r} is outside the allowed range {left}{lo}, {hi}{right}")


@dataclass(frozen=True)
class CoilParameters:
    """Electric subsystem (Eq. 2).

    - ``n_turns``: 200 turns. Assumption: chosen so that the steady current
      u/R = 12 V / 5.3 ohm = 2.26 A gives about 450 ampere-turns, twice the
      pull-in MMF at full air gap (a typical design margin).
    - ``r20_ohm``: 4.6 ohm at 20 deg C, Bosch CNG injector service data
      (4.6 ohm +- 0.5 ohm). Gives 5.3 ohm (the paper's Fig. 5) at 58.7 deg C.
    - ``t_ref_C``: reference temperature of ``r20_ohm`` [deg C].
    Copper law: R(T) = r20 (234.5 + T) / (234.5 + t_ref) (alpha_20 = 0.393 %/K).
    """

    n_turns: float = 200.0
    r20_ohm: float = 4.6
    t_ref_C: float = 20.0

    def __post_init__(self) -> None:
        _check("coil.n_turns", self.n_turns, 1.0, 1e5)
        _check("coil.r20_ohm", self.r20_ohm, 0.0, 1e4, lo_open=True)
        _check("coil.t_ref_C", self.t_ref_C, -60.0, 200.0)

    def resistance_ohm(self, coil_temp_C: float) -> float:
        """Coil resistance [ohm] at coil temperature [deg C] (copper)."""
        return self.r20_ohm * (COPPER_T0_C + coil_temp_C) / (COPPER_T0_C + self.t_ref_C)


def _default_core() -> BHCurve:
    return saturating_curve(
        "core", mu_r_initial=1500.0, j_sat_T=1.5,
        source="assumption: ferritic stainless solenoid steel (1.4105 type), "
               "mu_r,i ~ 1500, J_s ~ 1.5 T; arctan curve in place of a measured table")


def _default_casing() -> BHCurve:
    return saturating_curve(
        "casing", mu_r_initial=2500.0, j_sat_T=1.9,
        source="assumption: low-carbon free-cutting steel, mu_r,i ~ 2500, J_s ~ 1.9 T")


def _default_plunger() -> BHCurve:
    return saturating_curve(
        "plunger", mu_r_initial=1200.0, j_sat_T=1.45,
        source="assumption: ferritic stainless armature steel, mu_r,i ~ 1200, J_s ~ 1.45 T")


@dataclass(frozen=True)
class MagneticParameters:
    """Magnetic ring (Eqs. 1, 3-7): core, casing, plunger and the air gap.

    Path lengths l and cross-sections A (Fig. 3 of the paper; the paper gives
    no numbers, so these are assumptions for a gasoline-derived injector with a
    4 mm plunger radius): core l1+l3 = 25 mm over 50 mm^2, casing l1+l2 = 30 mm
    over 60 mm^2, plunger l4 = 8 mm over 50 mm^2, pole face (gap) area =
    plunger area (Eq. 9). ``g_residual_m`` = 50 um: the non-magnetic residual
    gap at the upper stop (assumption; it keeps the needle from sticking).
    Air gap g = g_residual + stroke - x (DESIGN.md).
    """

    core: BHCurve = field(default_factory=_default_core)
    casing: BHCurve = field(default_factory=_default_casing)
    plunger: BHCurve = field(default_factory=_default_plunger)
    l_core_m: float = 25e-3
    a_core_m2: float = 50e-6
    l_casing_m: float = 30e-3
    a_casing_m2: float = 60e-6
    l_plunger_m: float = 8e-3
    a_plunger_m2: float = 50e-6
    a_gap_m2: float = 50e-6
    g_residual_m: float = 50e-6

    def __post_init__(self) -> None:
        for name in ("l_core_m", "l_casing_m", "l_plunger_m"):
            _check(f"magnetic.{name}", getattr(self, name), 0.0, 1.0, lo_open=True)
        for name in ("a_core_m2", "a_casing_m2", "a_plunger_m2", "a_gap_m2"):
            _check(f"magnetic.{name}", getattr(self, name), 0.0, 1e-2, lo_open=True)
        _check("magnetic.g_residual_m", self.g_residual_m, 0.0, 1e-2, lo_open=True)


@dataclass(frozen=True)
class MechanicalParameters:
    """Needle and plunger (Eqs. 11-13).

    - ``stroke_m``: 0.30 mm. Assumption: CNG injectors need a larger flow area
      than gasoline ones; 0.3 mm matches the 0.05 mm/div traces of Fig. 6.
    - ``mass_kg``: 4.0 g needle + plunger (assumption, typical for a
      gasoline-derived injector).
    - ``k_spring_N_per_m``: 5 kN/m; ``f_preload_N``: 5 N (assumption: together
      with the gas force the needle is held with ~13 N at 9.3 bar).
    - ``k_damping_Ns_per_m``: 0.5 N s/m (assumption: gas gives almost no
      damping, damping ratio ~ 0.06; the reason the needle bounces, section 1).
    - ``k_gas_N_per_bar``: 0.82 N/bar, measured in the paper (Eq. 11).
    - ``k_res_upper`` / ``k_res_lower``: coefficients of restitution (Eq. 13)
      at the upper (pole) and lower (seat) stop (assumption, 0.6 and 0.6).
    - ``v_stick_m_s``: below this rebound speed the needle comes to rest at
      the stop (a numerical device to end the infinite bounce sequence; a
      rebound of 5 mm/s rises about 4 nm).
    """

    stroke_m: float = 0.30e-3
    mass_kg: float = 4.0e-3
    k_spring_N_per_m: float = 5.0e3
    f_preload_N: float = 5.0
    k_damping_Ns_per_m: float = 0.5
    k_gas_N_per_bar: float = 0.82
    k_res_upper: float = 0.6
    k_res_lower: float = 0.6
    v_stick_m_s: float = 5e-3

    def __post_init__(self) -> None:
        _check("mechanics.stroke_m", self.stroke_m, 0.0, 0.02, lo_open=True)
        _check("mechanics.mass_kg", self.mass_kg, 0.0, 1.0, lo_open=True)
        _check("mechanics.k_spring_N_per_m", self.k_spring_N_per_m, 0.0, 1e7)
        _check("mechanics.f_preload_N", self.f_preload_N, 0.0, 1e3)
        _check("mechanics.k_damping_Ns_per_m", self.k_damping_Ns_per_m, 0.0, 1e3)
        _check("mechanics.k_gas_N_per_bar", self.k_gas_N_per_bar, 0.0, 100.0)
        _check("mechanics.k_res_upper", self.k_res_upper, 0.0, 1.0, lo_open=True, hi_open=True)
        _check("mechanics.k_res_lower", self.k_res_lower, 0.0, 1.0, lo_open=True, hi_open=True)
        _check("mechanics.v_stick_m_s", self.v_stick_m_s, 0.0, 1.0, lo_open=True)


@dataclass(frozen=True)
class PowerStageParameters:
    """Power stage (section 3.1 and the drive of section 4.2).

    - ``u_clamp_V``: 48 V clamp (Zener) that takes the current down on
      switch-off (assumption, a common injector-driver clamp).
    - ``sense_stage``: the paper's special stage that keeps a small current
      flowing while the valve closes, so the needle stays observable. When
      off (state 2 of the drive), the coil sees ``u_sense_V`` through
      ``r_sense_ohm`` (still clamped at -u_clamp): 2 V through 20 ohm give
      about 80 mA (assumption: small enough not to hold the needle open).
      Without it, off means clamp until the current is zero, then open circuit.
    """

    u_clamp_V: float = 48.0
    sense_stage: bool = True
    u_sense_V: float = 2.0
    r_sense_ohm: float = 20.0

    def __post_init__(self) -> None:
        _check("power_stage.u_clamp_V", self.u_clamp_V, 0.0, 1000.0, lo_open=True)
        _check("power_stage.u_sense_V", self.u_sense_V, 0.0, 100.0)
        _check("power_stage.r_sense_ohm", self.r_sense_ohm, 0.0, 1e5, lo_open=True)


@dataclass(frozen=True)
class InjectorParameters:
    """All parameters of one injector (the plant of one cylinder)."""

    coil: CoilParameters = field(default_factory=CoilParameters)
    magnetic: MagneticParameters = field(default_factory=MagneticParameters)
    mechanics: MechanicalParameters = field(default_factory=MechanicalParameters)
    power_stage: PowerStageParameters = field(default_factory=PowerStageParameters)

    def with_changes(self, **changes: float) -> "InjectorParameters":
        """A copy with dotted-name changes, e.g. ``with_changes(**{"mechanics.mass_kg": 5e-3})``."""
        groups: dict[str, dict[str, float]] = {}
        for dotted, value in changes.items():
            group, _, name = dotted.partition(".")
            if not name or not hasattr(self, group) or not hasattr(getattr(self, group), name):
                raise ValueError(f"unknown parameter {dotted!r}")
            groups.setdefault(group, {})[name] = value
        return dataclasses.replace(self, **{
            g: dataclasses.replace(getattr(self, g), **vals) for g, vals in groups.items()})


@dataclass(frozen=True)
class OperatingPoint:
    """Environment of one injection event.

    Defaults: the paper's Fig. 5 operating point, 9.3 bar and 12 V with a
    5.3 ohm hot coil, i.e. 58.7 deg C for the default 4.6 ohm (20 deg C) coil.
    """

    u_supply_V: float = 12.0
    p_gas_bar: float = 9.3
    coil_temp_C: float = 58.7

    def __post_init__(self) -> None:
        _check("operating_point.u_supply_V", self.u_supply_V, 0.0, 60.0)
        _check("operating_point.p_gas_bar", self.p_gas_bar, 0.0, 30.0)
        _check("operating_point.coil_temp_C", self.coil_temp_C, -60.0, 200.0)


def default_injector() -> InjectorParameters:
    """The default CNG injector (see each dataclass for the sources)."""
    return InjectorParameters()
