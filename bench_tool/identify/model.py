"""The fitted model: a named parameter vector <-> plant parameters and effects.

The fit works on a vector ``z`` of free parameters in *natural units*: for a
positive parameter ``p = prior * exp(z)`` (so ``z`` is a relative change, 0.01
= +1 %), for one that may be zero or is bounded on both sides (restitution,
effect strengths) ``p = prior + scale * z``. Every parameter has a unit, a
physical range, a prior value and the source of that prior.

Names are the plant's dotted names (``mechanics.mass_kg``), plus
``magnetic.<material>.mu_r`` / ``magnetic.<material>.j_sat_T`` for the B-H
curves (built with :func:`ecu_emulator.plant.saturating_curve`, Eq. 1) and
``effect.<name>`` for the strength of an effect of the library.

:class:`ModelSpace` holds the full set of values; :meth:`ModelSpace.build`
turns values into ``(InjectorParameters, effects)`` for the simulator.
Presets: ``injector`` (the default CNG injector: priors from
:func:`default_injector`) and ``msl-solenoid`` (the Modelica FluxTubes
solenoid of ``shared/data/external``: priors from its README and the
AdvancedSolenoid geometry). ``--prior FILE.json`` adds or overrides values.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
from scipy.optimize import brentq

from ecu_emulator.plant import EFFECTS, InjectorParameters, default_injector, make_effect
from ecu_emulator.plant.materials import MU_0, BHCurve, saturating_curve

MATERIALS = ("core", "casing", "plunger")
#: Largest saturation polarisation [T] a curve may have: saturating_curve's
#: table ends at 4e5 A/m, where B = 0.503 T + J_s must stay below b_max_T = 3 T.
J_SAT_MAX_T = 2.4


class ModelError(ValueError):
    """A parameter name, value or prior file the model cannot use."""


@dataclass(frozen=True)
class ParamSpec:
    """One model parameter.

    ``lo``/``hi`` are physical bounds [unit]; ``log`` selects the relative
    (multiplicative) parametrisation, else ``scale`` [unit] is the size of one
    unit of z. ``group`` is one of electric, magnetic, mechanical, effect.
    """

    name: str
    unit: str
    prior: float
    lo: float
    hi: float
    log: bool
    source: str
    scale: float = 1.0
    group: str = ""
    description: str = ""

    def to_z(self, value: float) -> float:
        """Natural-unit coordinate of a physical value."""
        if self.log:
            return math.log(value / self.prior)
        return (value - self.prior) / self.scale

    def from_z(self, z: float) -> float:
        """Physical value of a natural-unit coordinate."""
        if self.log:
            # an unidentifiable parameter's confidence bound may be astronomically
            # wide; saturate instead of overflowing
            return self.prior * math.exp(min(max(z, -700.0), 700.0))
        return self.prior + self.scale * z

    def z_bounds(self) -> tuple[float, float]:
        return self.to_z(self.lo), self.to_z(self.hi)


# --------------------------------------------------------------------------- B-H priors


def curve_parameters(curve: BHCurve) -> tuple[float, float]:
    """(mu_r initial, J_s [T]) of a curve made by ``saturating_curve`` (recovered from its table).

    mu_r from the first segment, J_s from the last point, where
    B - mu_0 H = J_s (2/pi) atan(pi (mu_r - 1) mu_0 H / (2 J_s)) is solved for J_s.
    """
    mu_r = curve.mu_r_initial()
    h, b = curve.h_A_per_m[-1], curve.b_T[-1]
    j_meas = b - MU_0 * h

    def gap(j: float) -> float:
        return j * (2 / math.pi) * math.atan(math.pi * (mu_r - 1) * MU_0 * h / (2 * j)) - j_meas

    try:
        j_sat = brentq(gap, j_meas * 0.999, j_meas * 3.0)
    except ValueError:
        j_sat = j_meas
    return float(mu_r), float(j_sat)


# --------------------------------------------------------------------------- presets


def _injector_specs(base: InjectorParameters) -> list[ParamSpec]:
    """Parameter specs of the default injector, priors from its dataclasses."""
    c, m, mech = base.coil, base.magnetic, base.mechanics
    src = "default_injector() (see ecu_emulator/plant/parameters.py)"
    specs = [
        ParamSpec("coil.n_turns", "-", c.n_turns, c.n_turns / 2, c.n_turns * 2, True, src,
                  group="electric", description="coil turns"),
        ParamSpec("coil.r20_ohm", "ohm", c.r20_ohm, c.r20_ohm / 2, c.r20_ohm * 2, True, src,
                  group="electric", description="coil resistance at t_ref (copper law)"),
    ]
    for name in MATERIALS:
        mu_r, j_sat = curve_parameters(getattr(m, name))
        specs += [
            ParamSpec(f"magnetic.{name}.mu_r", "-", mu_r, max(mu_r / 5, 20.0), mu_r * 5, True,
                      getattr(m, name).source or src, group="magnetic",
                      description=f"initial relative permeability, {name} (B-H, Eq. 1)"),
            ParamSpec(f"magnetic.{name}.j_sat_T", "T", j_sat, max(j_sat / 2, 0.3),
                      min(j_sat * 1.5, J_SAT_MAX_T), True, getattr(m, name).source or src,
                      group="magnetic", description=f"saturation polarisation, {name} (B-H, Eq. 1)"),
        ]
    for name, desc in (("l_core_m", "core path length"), ("l_casing_m", "casing path length"),
                       ("l_plunger_m", "plunger path length"), ("a_core_m2", "core area"),
                       ("a_casing_m2", "casing area"), ("a_plunger_m2", "plunger area"),
                       ("a_gap_m2", "pole-face (gap) area"),
                       ("g_residual_m", "residual air gap at the upper stop")):
        v = getattr(m, name)
        unit = "m^2" if name.startswith("a_") else "m"
        lo, hi = (v / 5, v * 5) if name == "g_residual_m" else (v / 2, v * 2)
        specs.append(ParamSpec(f"magnetic.{name}", unit, v, lo, hi, True, src, group="magnetic",
                               description=desc))
    specs += [
        ParamSpec("mechanics.stroke_m", "m", mech.stroke_m, mech.stroke_m * 0.7,
                  min(mech.stroke_m * 1.4, 0.0199), True, src, group="mechanical",
                  description="needle stroke"),
        ParamSpec("mechanics.mass_kg", "kg", mech.mass_kg, mech.mass_kg / 3, mech.mass_kg * 3, True,
                  src, group="mechanical", description="moving mass (needle + plunger)"),
        _maybe_zero("mechanics.k_spring_N_per_m", "N/m", mech.k_spring_N_per_m, 5e3, src,
                    "mechanical", "spring rate"),
        _maybe_zero("mechanics.f_preload_N", "N", mech.f_preload_N, 5.0, src, "mechanical",
                    "spring preload"),
        _maybe_zero("mechanics.k_damping_Ns_per_m", "N s/m", mech.k_damping_Ns_per_m, 0.5, src,
                    "mechanical", "viscous damping"),
        _maybe_zero("mechanics.k_gas_N_per_bar", "N/bar", mech.k_gas_N_per_bar, 0.82, src,
                    "mechanical", "gas force per bar (Eq. 11)"),
        ParamSpec("mechanics.k_res_upper", "-", mech.k_res_upper, 0.02, 0.97, False, src, 0.1,
                  "mechanical", "restitution at the upper stop (Eq. 13)"),
        ParamSpec("mechanics.k_res_lower", "-", mech.k_res_lower, 0.02, 0.97, False, src, 0.1,
                  "mechanical", "restitution at the seat (Eq. 13)"),
    ]
    return specs


def _maybe_zero(name: str, unit: str, prior: float, typical: float, src: str, group: str,
                desc: str) -> ParamSpec:
    """A non-negative parameter: relative when its prior is > 0, linear from 0 otherwise."""
    if prior > 0:
        return ParamSpec(name, unit, prior, prior / 4, prior * 4, True, src, group=group,
                         description=desc)
    return ParamSpec(name, unit, 0.0, 0.0, 20 * typical, False, src, typical, group, desc)


def effect_spec(name: str) -> ParamSpec:
    """Strength of library effect ``name`` as a linear parameter from 0 (off)."""
    cls = EFFECTS[name]
    lo_t, hi_t = cls.typical
    # impact_law must stay below 1 (the plant's check). A lift-dependent gas force beyond
    # 1 is physical (the flow force of the open seat pulls the needle toward the pole) and
    # gets the common box: capped at 1, a foreign injector's 1.63 ended on the cap with the
    # held-out lift still 11x the noise (benchmark, lift_dependent_gas_force case 0)
    hi = {"impact_law": 0.95}.get(name, 4.0 * hi_t)
    return ParamSpec(f"effect.{name}", cls.unit, 0.0, 0.0, hi, False,
                     "candidate effect (ecu_emulator.plant.effects)", scale=hi_t, group="effect",
                     description=cls.summary)


#: The parameters the injector fit frees by default (the rest is held at the
#: prior): the B-H curve of the core (the smallest iron section saturates
#: first; the three materials in series cannot be told apart from terminal
#: data), coil, gap and all mechanical parameters of Eqs. 11-13.
INJECTOR_FREE = (
    "coil.n_turns", "coil.r20_ohm", "magnetic.core.mu_r", "magnetic.core.j_sat_T",
    "magnetic.g_residual_m", "magnetic.a_gap_m2", "mechanics.stroke_m", "mechanics.mass_kg",
    "mechanics.k_spring_N_per_m", "mechanics.f_preload_N", "mechanics.k_damping_Ns_per_m",
    "mechanics.k_gas_N_per_bar", "mechanics.k_res_upper", "mechanics.k_res_lower",
)

#: The Modelica FluxTubes solenoid of shared/data/external (its README and the
#: AdvancedSolenoid geometry: r_arm 5 mm, l_arm 26 mm, yoke 13.5/15 mm x 35 mm,
#: pole 6.5 mm). Values the README states are sources "README"; the rest are
#: assumptions from the geometry.
MSL_SOLENOID = {
    "coil.n_turns": (957.0, "data/external/README.md: 957 turns"),
    "coil.r20_ohm": (10.0, "data/external/README.md: 10 ohm in all"),
    "coil.t_ref_C": (20.0, "assumption: coil temperature not recorded"),
    "magnetic.core.mu_r": (1000.0, "assumption: free-cutting steel 9SMnPb28 (MSL material)"),
    "magnetic.core.j_sat_T": (1.6, "assumption: free-cutting steel 9SMnPb28"),
    "magnetic.casing.mu_r": (1000.0, "assumption: 9SMnPb28"),
    "magnetic.casing.j_sat_T": (1.6, "assumption: 9SMnPb28"),
    "magnetic.plunger.mu_r": (1000.0, "assumption: 9SMnPb28"),
    "magnetic.plunger.j_sat_T": (1.6, "assumption: 9SMnPb28"),
    "magnetic.l_core_m": (10e-3, "geometry: pole 6.5 mm + pole bottom 3.5 mm"),
    "magnetic.a_core_m2": (78.5e-6, "geometry: pole radius 5 mm"),
    "magnetic.l_casing_m": (45e-3, "geometry: yoke 35 mm + bottom/top radial paths"),
    "magnetic.a_casing_m2": (134e-6, "geometry: yoke ring 13.5-15 mm"),
    "magnetic.l_plunger_m": (26e-3, "geometry: armature length 26 mm"),
    "magnetic.a_plunger_m2": (78.5e-6, "geometry: armature radius 5 mm"),
    "magnetic.a_gap_m2": (78.5e-6, "geometry: armature radius 5 mm"),
    "magnetic.g_residual_m": (0.33e-3, "README: stopper at 0.25 mm + 0.65 mm radial guide gap "
                                       "(about 0.08 mm equivalent)"),
    "mechanics.stroke_m": (4.75e-3, "data/external/README.md: 5 mm to 0.25 mm"),
    "mechanics.mass_kg": (0.026, "data/external/README.md: armature about 16 g + 0.01 kg load"),
    "mechanics.k_spring_N_per_m": (0.0, "data/external/README.md: no return spring"),
    "mechanics.f_preload_N": (0.0, "data/external/README.md: no return spring"),
    "mechanics.k_damping_Ns_per_m": (0.0, "assumption: no viscous damping in the MSL model"),
    "mechanics.k_gas_N_per_bar": (0.0, "no gas"),
    "mechanics.k_res_upper": (0.5, "assumption: elastic stopper (c = 1e11 N/m, d = 400 N s/m)"),
    "mechanics.k_res_lower": (0.5, "assumption (never hit: no switch-off)"),
    "mechanics.v_stick_m_s": (5e-3, "plant default"),
}

#: Ranges (factors on the prior) that differ from the injector's for the solenoid:
#: at a 5 mm gap over a 5 mm pole radius the fringing field makes the effective
#: gap area several times the pole face.
MSL_RANGES = {"magnetic.a_gap_m2": (0.5, 6.0), "magnetic.g_residual_m": (0.3, 10.0)}

#: The resistance is the README's (and the settled current's, 12 V / 1.2 A) and
#: stays fixed; the geometry, B-H and mechanics are assumptions and are fitted.
#: The turns are fitted too, as *effective* turns: the paper's one-loop circuit
#: links all flux with all turns, the AdvancedSolenoid splits the coil's MMF
#: along the yoke (measured: with 957 turns held the paper's model fits 30x worse).
MSL_FREE = (
    "coil.n_turns", "magnetic.plunger.mu_r", "magnetic.plunger.j_sat_T",
    "magnetic.g_residual_m", "magnetic.a_gap_m2", "mechanics.stroke_m", "mechanics.mass_kg",
    "mechanics.k_res_upper",
)

PRESETS = ("injector", "msl-solenoid")


# --------------------------------------------------------------------------- the space


#: How the model's coil is driven (``--drive``). ``recorded``: with the recorded
#: terminal voltage throughout (the power stage plays no part); ``sense-stage``:
#: with it while the supply is on, and while it is off with the sense stage as the
#: data show it (:func:`.events.off_stage_from_data`; the recorded voltage where
#: the off state is no sense stage); ``pattern``: the modelled power stage with the
#: drive pattern read from the record.
DRIVES = ("recorded", "sense-stage", "pattern")


@dataclass(frozen=True)
class MagneticDescription:
    """One magnetic description of a :class:`ModelSpace` (``variant``: a name of
    :data:`.initial.MAGNETIC_VARIANTS`), as its specs, values and free set of the
    magnetic parameters and the turns (:func:`_is_magnetic`): what
    :meth:`ModelSpace.set_magnetics` puts into a space whose mechanics stay as they are."""

    variant: str
    iron: str
    specs: Mapping[str, "ParamSpec"]
    values: Mapping[str, float]
    free: tuple[str, ...]


def _is_magnetic(name: str) -> bool:
    """Part of a magnetic description: the circuit's parameters and the turns."""
    return name.startswith("magnetic.") or name == "coil.n_turns"


@dataclass
class ModelSpace:
    """All model parameters: specs by name, current values, the free set.

    ``base`` carries everything that is not a parameter here (power stage,
    v_stick, t_ref). Effects appear as ``effect.<name>`` parameters once added
    with :meth:`add_effect`.
    """

    base: InjectorParameters
    specs: dict[str, ParamSpec]
    values: dict[str, float]
    free: tuple[str, ...]
    preset: str = "injector"
    notes: list[str] = field(default_factory=list)
    #: one of :data:`DRIVES`
    drive: str = "recorded"
    #: ``paper``: core, casing and plunger each with its own B-H curve and area (the
    #: paper's Fig. 3); ``single``: one iron path, casing and plunger take the core's
    #: curve and area (what terminal data can tell apart)
    iron: str = "paper"
    #: start values a heuristic of :mod:`.initial` proposed (or replaced) and that lost
    #: the comparison at the start: what proposed them -> values; the base fit tries
    #: them too (:mod:`.basefit`), as the comparison of two unfitted starts says little
    alternative_starts: dict[str, dict[str, float]] = field(default_factory=dict)
    #: shape settings of added effects (effect -> keyword -> value, e.g. the hysteron's
    #: ``width_Wb``): chosen when the effect is tested (:mod:`.pipeline`), not fitted
    effect_shapes: dict[str, dict[str, float]] = field(default_factory=dict)
    #: every magnetic description the data's static psi-i fit gave (variant -> description):
    #: the base fit is run with the others too when this space's leaves the held-out data
    #: above the noise (:func:`.pipeline.fit_paper_model`)
    magnetic_descriptions: dict[str, MagneticDescription] = field(default_factory=dict)

    @property
    def voltage_driven(self) -> bool:
        """The coil sees the recorded terminal voltage (at least while the supply is on)."""
        return self.drive in ("recorded", "sense-stage")

    def copy(self) -> "ModelSpace":
        return ModelSpace(self.base, dict(self.specs), dict(self.values), tuple(self.free),
                          self.preset, list(self.notes), self.drive, self.iron,
                          {k: dict(v) for k, v in self.alternative_starts.items()},
                          {k: dict(v) for k, v in self.effect_shapes.items()},
                          dict(self.magnetic_descriptions))

    # --- magnetic description
    def use_single_iron(self, knee: bool = False) -> None:
        """One iron path (:attr:`iron` ``single``) with the core's area free; with ``knee``
        the core's B-H curve gets a knee-shape parameter (:func:`knee_bh_curve`).

        With one iron path of free area the circuit has a scale the terminals do not
        see (:data:`SINGLE_IRON_SCALE`); the fit may end anywhere along it and the report
        names its parameters (:func:`.pipeline.report`)."""
        self.iron = "single"
        extra = ["magnetic.a_core_m2"]
        if knee:
            self.specs[KNEE] = ParamSpec(KNEE, "-", 1.5, 0.3, 8.0, True,
                                         "knee shape of the core's B-H curve (fitted)",
                                         group="magnetic",
                                         description="knee sharpness s of J = J_s x/(1+x^s)^(1/s)")
            self.values[KNEE] = 1.5
            extra.append(KNEE)
        a = self.specs["magnetic.a_core_m2"]
        self.specs["magnetic.a_core_m2"] = dataclasses.replace(a, lo=a.prior / 20, hi=a.prior * 20)
        self.free = tuple(self.free) + tuple(n for n in extra if n not in self.free)

    @property
    def magnetic_variant(self) -> str:
        """The name of this space's magnetic description (:data:`.initial.MAGNETIC_VARIANTS`)."""
        if self.iron == "single":
            return "single-knee" if KNEE in self.specs else "single"
        return "paper"

    def magnetics(self) -> MagneticDescription:
        """This space's magnetic description, to be put into another space later."""
        names = [n for n in self.specs if _is_magnetic(n)]
        return MagneticDescription(self.magnetic_variant, self.iron,
                                   {n: self.specs[n] for n in names},
                                   {n: self.values[n] for n in names},
                                   tuple(n for n in self.free if _is_magnetic(n)))

    def set_magnetics(self, desc: MagneticDescription) -> None:
        """Replace the magnetic description (parameters, boxes, free set) by ``desc``."""
        for n in [n for n in self.specs if _is_magnetic(n)]:
            del self.specs[n]
            self.values.pop(n, None)
        self.specs.update(desc.specs)
        self.values.update(desc.values)
        self.free = tuple(n for n in self.free if not _is_magnetic(n)) + desc.free
        self.iron = desc.iron

    # --- effects
    @property
    def effects(self) -> tuple[str, ...]:
        """Names of the effects in the model (strength parameter present)."""
        return tuple(n.split(".", 1)[1] for n in self.specs if n.startswith("effect."))

    def add_effect(self, name: str, strength: float = 0.0, free: bool = True) -> None:
        """Add library effect ``name`` at ``strength`` (free by default)."""
        if name not in EFFECTS:
            raise ModelError(f"unknown effect {name!r}; known: {', '.join(EFFECTS)}")
        spec = effect_spec(name)
        key = spec.name
        self.specs[key] = spec
        self.values[key] = float(strength)
        if free and key not in self.free:
            self.free = self.free + (key,)

    # --- values
    def set_value(self, name: str, value: float) -> None:
        if name not in self.specs:
            raise ModelError(f"unknown model parameter {name!r}")
        spec = self.specs[name]
        if not (spec.lo <= value <= spec.hi):
            # a prior outside the default range widens the range (it is the user's data)
            lo, hi = min(spec.lo, value), max(spec.hi, value)
            spec = dataclasses.replace(spec, lo=lo, hi=hi)
        self.specs[name] = spec
        self.values[name] = float(value)

    def z_of(self, names: Iterable[str], values: Mapping[str, float] | None = None) -> np.ndarray:
        vals = self.values if values is None else values
        return np.array([self.specs[n].to_z(vals[n]) for n in names])

    def values_from_z(self, names: Iterable[str], z: np.ndarray) -> dict[str, float]:
        out = dict(self.values)
        for n, zi in zip(names, z, strict=False):
            out[n] = self.specs[n].from_z(float(zi))
        return out

    def bounds(self, names: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
        pairs = [self.specs[n].z_bounds() for n in names]
        if not pairs:
            return np.zeros(0), np.zeros(0)
        lo, hi = zip(*pairs, strict=False)
        return np.array(lo), np.array(hi)

    # --- to the plant
    def bh_key(self, values: Mapping[str, float]) -> tuple[float, ...]:
        """(mu_r, J_s, knee) of core, casing, plunger (knee 0: the arctan law)."""
        mats = ("core",) * 3 if self.iron == "single" else MATERIALS
        return tuple(values.get(f"magnetic.{m}.{p}", 0.0) for m in mats
                     for p in ("mu_r", "j_sat_T", "knee"))

    def effects_key(self, values: Mapping[str, float]) -> tuple[tuple[str, float], ...]:
        return tuple((e, values[f"effect.{e}"]) for e in self.effects if values[f"effect.{e}"] > 0)

    def build(self, values: Mapping[str, float] | None = None) -> tuple[InjectorParameters, tuple]:
        """(InjectorParameters, effects) for a full set of values."""
        vals = self.values if values is None else values
        return self.build_params(vals), self.build_effects(vals)

    def build_params(self, values: Mapping[str, float]) -> InjectorParameters:
        changes = {n: v for n, v in values.items()
                   if not n.startswith("effect.") and n.count(".") == 1}
        if self.iron == "single":
            a = values["magnetic.a_core_m2"]
            changes |= {"magnetic.a_casing_m2": a, "magnetic.a_plunger_m2": a}
        params = self.base.with_changes(**changes)
        curves = _curves(self.bh_key(values))
        return dataclasses.replace(params, magnetic=dataclasses.replace(params.magnetic, **curves))

    def build_effects(self, values: Mapping[str, float]) -> tuple:
        return tuple(make_effect(e, s, **self.effect_shapes.get(e, {}))
                     for e, s in self.effects_key(values))


#: The parameters of one iron path that scale out together: N -> s N, A_gap -> A_gap / s^2,
#: A_core -> A_core / s, (mu_r - 1) -> (mu_r - 1) / s give the same flux linkage, current and
#: force (only the vacuum slope mu_0 H of deep saturation tells them apart). Measured: a
#: current-only fit ended with the turns 112 % off the truth at a 2.9 % standard error.
SINGLE_IRON_SCALE = ("coil.n_turns", "magnetic.a_gap_m2", "magnetic.a_core_m2",
                     "magnetic.core.mu_r")

#: Name of the knee-shape parameter of the core's B-H curve (single iron path only).
KNEE = "magnetic.core.knee"


def knee_bh_curve(name: str, mu_r_initial: float, j_sat_T: float, knee: float) -> BHCurve:
    """B = mu_0 H + J_s x / (1 + x^s)^(1/s), x = (mu_r - 1) mu_0 H / J_s: a saturating
    curve with initial permeability mu_r, saturation polarisation J_s and knee sharpness
    s (s = 1: the Froehlich-Kennelly law; large s: a sharp knee). Sampled like
    :func:`~ecu_emulator.plant.saturating_curve`."""
    h = np.concatenate([[0.0], np.geomspace(1.0, 4e5, 79)])
    x = (mu_r_initial - 1) * MU_0 * h / j_sat_T
    b = MU_0 * h + j_sat_T * x / (1 + x ** knee) ** (1 / knee)
    return BHCurve(name=name, h_A_per_m=tuple(h), b_T=tuple(b), source="fitted (knee shape)")


_CURVE_CACHE: dict[tuple[float, ...], dict[str, BHCurve]] = {}


def _curves(key: tuple[float, ...]) -> dict[str, BHCurve]:
    """B-H curves for (mu_r, J_s) of core, casing, plunger (cached: rebuilding costs ~0.3 ms)."""
    got = _CURVE_CACHE.get(key)
    if got is None:
        if len(_CURVE_CACHE) > 4096:
            _CURVE_CACHE.clear()
        got = {}
        for k, m in enumerate(MATERIALS):
            mu_r, j_sat, knee = key[3 * k], key[3 * k + 1], key[3 * k + 2]
            if knee > 0:
                got[m] = knee_bh_curve(m, max(mu_r, 1.001), j_sat, knee)
            else:
                got[m] = saturating_curve(m, mu_r_initial=max(mu_r, 1.001), j_sat_T=j_sat,
                                          source="fitted (bench_tool.identify)")
        _CURVE_CACHE[key] = got
    return got


def make_space(preset: str = "injector", prior: Mapping[str, float] | None = None,
               free: Iterable[str] | None = None) -> ModelSpace:
    """The model space of a preset, with optional prior overrides and free set."""
    if preset not in PRESETS:
        raise ModelError(f"unknown model preset {preset!r}; known: {', '.join(PRESETS)}")
    base = default_injector()
    notes: list[str] = []
    if preset == "msl-solenoid":
        base = base.with_changes(**{"coil.t_ref_C": MSL_SOLENOID["coil.t_ref_C"][0],
                                    "mechanics.v_stick_m_s": MSL_SOLENOID["mechanics.v_stick_m_s"][0]})
    specs = {s.name: s for s in _injector_specs(base)}
    values = {n: s.prior for n, s in specs.items()}
    space = ModelSpace(base, specs, values, tuple(INJECTOR_FREE), preset, notes)
    if preset == "msl-solenoid":
        for name, (value, source) in MSL_SOLENOID.items():
            if name in space.specs:
                spec = space.specs[name]
                spec = _respec(spec, value, source)
                if name in MSL_RANGES:
                    f_lo, f_hi = MSL_RANGES[name]
                    spec = dataclasses.replace(spec, lo=value * f_lo, hi=value * f_hi)
                space.specs[name] = spec
                space.values[name] = value
        space.free = tuple(MSL_FREE)
    for name, value in (prior or {}).items():
        if name in ("coil.t_ref_C", "mechanics.v_stick_m_s") or name.startswith("power_stage."):
            try:
                space.base = space.base.with_changes(**{name: value})
            except (ValueError, TypeError) as exc:
                raise ModelError(f"prior {name} = {value!r}: {exc}") from None
            continue
        if name not in space.specs:
            raise ModelError(f"unknown model parameter {name!r} in the prior; known: "
                             + ", ".join(space.specs))
        space.specs[name] = _respec(space.specs[name], float(value), "--prior / --set")
        space.values[name] = float(value)
    if free is not None:
        free = tuple(free)
        for name in free:
            if name not in space.specs:
                raise ModelError(f"unknown model parameter {name!r} in --free; known: "
                                 + ", ".join(space.specs))
        space.free = free
    return space


def _respec(spec: ParamSpec, value: float, source: str) -> ParamSpec:
    """The spec re-centred on a new prior value (same relative range)."""
    if spec.log and value > 0:
        ratio_lo, ratio_hi = spec.lo / spec.prior, spec.hi / spec.prior
        hi = value * ratio_hi
        if spec.name.endswith("j_sat_T"):
            hi = min(hi, J_SAT_MAX_T)
        if spec.name == "mechanics.stroke_m":
            hi = min(hi, 0.0199)
        return dataclasses.replace(spec, prior=value, lo=value * ratio_lo, hi=hi, source=source)
    if spec.log and value == 0:
        typical = spec.prior if spec.prior > 0 else 1.0
        return dataclasses.replace(spec, prior=0.0, lo=0.0, hi=20 * typical, log=False,
                                   scale=typical, source=source)
    lo, hi = min(spec.lo, value), max(spec.hi, value)
    return dataclasses.replace(spec, prior=value, lo=lo, hi=hi, source=source)


def load_prior(path: str | Path) -> dict[str, float]:
    """Read a prior file: a JSON object ``{"name": value, ...}`` (or ``{"name": {"value": v}}``)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ModelError(f"{path}: cannot read the prior file ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ModelError(f"{path}: a prior file is a JSON object of name: value")
    out: dict[str, float] = {}
    for name, value in data.items():
        if isinstance(value, dict):
            value = value.get("value")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ModelError(f"{path}: prior {name!r} must be a finite number (got {value!r})")
        out[str(name)] = float(value)
    return out
