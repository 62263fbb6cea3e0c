"""Physical effects beyond the paper's model, each a switchable piece.

The paper's model (section 2) neglects leakage, iron losses and hysteresis
and uses one restitution coefficient. A "truth" plant can carry any of these
effects; the fitting loop (bench_tool.identify) tests them as candidate
extensions. Every effect has one ``strength`` in its own physical unit
(given in its docstring) and is off at strength 0.

Adding an effect is a local change: a subclass here that writes its slot(s)
of the kernel's parameter vector (and, only if it needs new physics, a slot
and a term in ``_kernel.py``), plus one line in ``EFFECTS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import numpy as np

from . import _kernel as k


@dataclass(frozen=True)
class Effect:
    """Base class: an effect with one strength parameter (unit in ``unit``)."""

    strength: float
    name: ClassVar[str] = ""
    unit: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    typical: ClassVar[tuple[float, float]] = (0.0, 0.0)  # range that visibly changes the default plant

    def __post_init__(self) -> None:
        if not np.isfinite(self.strength) or self.strength < 0:
            raise ValueError(f"effect {self.name}: strength = {self.strength!r} must be a finite "
                             "number >= 0")

    def apply(self, p: np.ndarray) -> None:
        """Write this effect into a kernel parameter vector (in place)."""
        raise NotImplementedError


@dataclass(frozen=True)
class EddyCurrent(Effect):
    """Lumped eddy currents in the solid iron: extra MMF k_e * dPhi/dt.

    Strength k_e in A per (Wb/s) (= siemens). Slows the current rise and the
    flux decay; the measured current carries the eddy MMF on top of Eq. 7.
    """

    name: ClassVar[str] = "eddy_current"
    unit: ClassVar[str] = "A/(Wb/s)"
    summary: ClassVar[str] = "eddy currents in the iron: extra MMF proportional to dPhi/dt"
    typical: ClassVar[tuple[float, float]] = (200.0, 2000.0)

    def apply(self, p: np.ndarray) -> None:
        p[k.P_EDDY] = self.strength


@dataclass(frozen=True)
class FluxLeakage(Effect):
    """Leakage flux that bypasses the working air gap.

    Strength: leakage permeance relative to the gap permeance at full stroke
    (dimensionless). Part of the coil flux then produces no force (Eq. 10
    applies to the gap flux only), most at large gaps.
    """

    name: ClassVar[str] = "flux_leakage"
    unit: ClassVar[str] = "-"
    summary: ClassVar[str] = "flux that bypasses the air gap and makes no force"
    typical: ClassVar[tuple[float, float]] = (0.1, 0.5)

    def apply(self, p: np.ndarray) -> None:
        p[k.P_LEAK] = self.strength


@dataclass(frozen=True)
class Hysteresis(Effect):
    """Rate-independent magnetic hysteresis: one play hysteron in the MMF.

    Strength: coercive MMF [A] (ampere-turns). ``width_Wb`` is the play's
    half-width (a shape setting, not a strength): 2 uWb by default, a few % of
    the default injector's working flux, so the loop closes within the current
    rise. The width of a real steel's loop is a property of the material in B,
    so in flux it grows with the iron section (and, in a fitted model, with the
    turns the flux linkage is divided by): the fitting loop chooses it per
    injector (``bench_tool.identify``).
    """

    name: ClassVar[str] = "hysteresis"
    unit: ClassVar[str] = "A"
    summary: ClassVar[str] = "magnetic hysteresis: a coercive MMF that follows the flux history"
    typical: ClassVar[tuple[float, float]] = (10.0, 60.0)
    width_Wb: float = 2e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (np.isfinite(self.width_Wb) and self.width_Wb > 0):
            raise ValueError(f"effect hysteresis: width_Wb = {self.width_Wb!r} must be a finite "
                             "number > 0")

    def apply(self, p: np.ndarray) -> None:
        p[k.P_HYST_MMF] = self.strength
        p[k.P_HYST_WIDTH] = self.width_Wb if self.strength > 0 else 0.0


@dataclass(frozen=True)
class StopAdhesion(Effect):
    """Adhesion at the pole stop (residual magnetism, oil film): the needle
    leaves the upper stop only when the net force exceeds it.

    Strength: adhesion force [N]. Delays the closing.
    """

    name: ClassVar[str] = "stop_adhesion"
    unit: ClassVar[str] = "N"
    summary: ClassVar[str] = "adhesion at the upper stop that delays the needle's release"
    typical: ClassVar[tuple[float, float]] = (1.0, 6.0)

    def apply(self, p: np.ndarray) -> None:
        p[k.P_ADHESION] = self.strength


@dataclass(frozen=True)
class LiftDependentGasForce(Effect):
    """Gas force that falls with lift as the seat pressure drop recovers
    (the paper takes it constant, Eq. 11).

    Strength: fraction of p * k_gas lost at full stroke [-], linear in lift.
    """

    name: ClassVar[str] = "lift_dependent_gas_force"
    unit: ClassVar[str] = "-"
    summary: ClassVar[str] = "gas force falling linearly with lift (flow force)"
    typical: ClassVar[tuple[float, float]] = (0.2, 0.8)

    def apply(self, p: np.ndarray) -> None:
        p[k.P_GAS_LIFT] = self.strength


@dataclass(frozen=True)
class CoilResistance(Effect):
    """A series resistance that does not follow the copper temperature law
    (harness, connector, power-stage on-resistance).

    Strength: extra resistance [ohm].
    """

    name: ClassVar[str] = "coil_resistance"
    unit: ClassVar[str] = "ohm"
    summary: ClassVar[str] = "series resistance that does not follow the copper temperature law"
    typical: ClassVar[tuple[float, float]] = (0.3, 1.5)

    def apply(self, p: np.ndarray) -> None:
        p[k.P_R_COIL] += self.strength


@dataclass(frozen=True)
class ImpactLaw(Effect):
    """Restitution that falls with impact speed: k = k_res (1 - s tanh(|v| / 1 m/s))
    in place of the constant k_res of Eq. 13.

    Strength s [-], below 1.
    """

    name: ClassVar[str] = "impact_law"
    unit: ClassVar[str] = "-"
    summary: ClassVar[str] = "coefficient of restitution that falls with impact velocity"
    typical: ClassVar[tuple[float, float]] = (0.2, 0.7)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.strength >= 1:
            raise ValueError(f"effect impact_law: strength = {self.strength!r} must be in [0, 1)")

    def apply(self, p: np.ndarray) -> None:
        p[k.P_IMPACT] = self.strength


#: The effect library, by name (read-only).
EFFECTS: MappingProxyType = MappingProxyType({cls.name: cls for cls in (
    EddyCurrent, FluxLeakage, Hysteresis, StopAdhesion, LiftDependentGasForce,
    CoilResistance, ImpactLaw)})


def make_effect(name: str, strength: float, **shape: float) -> Effect:
    """The library effect ``name`` at ``strength`` (``shape``: its shape settings, such as
    :attr:`Hysteresis.width_Wb`); ValueError for an unknown name."""
    try:
        cls = EFFECTS[name]
    except KeyError:
        raise ValueError(f"unknown effect {name!r}; known: {', '.join(EFFECTS)}") from None
    return cls(strength, **shape)
