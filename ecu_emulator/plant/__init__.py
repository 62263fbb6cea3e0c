"""Injector plant: the physics of the paper's section 2, nothing of CAN or control.

Components joined at clear ports: ``materials`` (B-H curves, Eq. 1),
``parameters`` (one dataclass per subsystem), ``drive`` (pulse patterns),
``effects`` (switchable physics beyond the paper), ``simulate`` (the compiled
integrator), ``reference`` (a solve_ivp reference), ``energy`` (Eq. 15),
``temperature`` (Eq. 14).
"""

from .drive import BrakePulse, DrivePattern, DriveState
from .effects import EFFECTS, Effect, make_effect
from .energy import EnergyWindow, bouncing_energy
from .materials import BHCurve, saturating_curve
from .parameters import (CoilParameters, InjectorParameters, MagneticParameters,
                         MechanicalParameters, OperatingPoint, PowerStageParameters,
                         default_injector)
from .simulate import Impact, Trace, simulate_batch, simulate_batch_driven, simulate_event

__all__ = [
    "BHCurve", "BrakePulse", "CoilParameters", "DrivePattern", "DriveState", "EFFECTS",
    "Effect", "EnergyWindow", "Impact", "InjectorParameters", "MagneticParameters",
    "MechanicalParameters", "OperatingPoint", "PowerStageParameters", "Trace",
    "bouncing_energy", "default_injector", "make_effect", "saturating_curve",
    "simulate_batch", "simulate_batch_driven", "simulate_event",
]
