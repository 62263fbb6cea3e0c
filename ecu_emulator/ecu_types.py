"""The ECU's public vocabulary: modes, optimiser states, reasons, reports.

Shared by ``ecu.py`` (which produces the reports) and ``can_node.py`` (which
puts them on the bus). The enumerations are those of
:mod:`cng_contract.enums` (the DBC's value tables), so a report field maps to
a raw signal value by ``.value`` and nothing is translated by hand. A quantity
that crosses the bus has the name of its DBC signal (``n_engine_rpm``,
``T_coil_degC``, ``iter_open``), on both sides.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# One definition of each enumeration, checked against the DBC's value tables
# (cng_contract.enums); re-exported here as the ECU's vocabulary.
from cng_contract.enums import ControlMode, OptimiserState, ReinitReason

__all__ = ["ControlMode", "CycleReport", "CylinderReport", "EcuStatus", "OperatingPointCommand",
           "OptimiserState", "PulsePatternUs", "ReinitReason", "UnsafePatternError"]


class UnsafePatternError(ValueError):
    """A requested pulse pattern lies outside the safe limits (names the limit)."""


@dataclass(frozen=True)
class PulsePatternUs:
    """Brake-pulse pattern of one cylinder in microseconds (section 4.2, Fig. 7).

    ``t_p_o_us`` is measured from switch-on, ``t_p_c_us`` from switch-off.
    A width of 0 means no brake pulse at that stop.
    """

    t_p_o_us: float
    t_b_o_us: float
    t_p_c_us: float
    t_b_c_us: float


@dataclass(frozen=True)
class OperatingPointCommand:
    """What the bench sets; ``None`` leaves a value unchanged."""

    u_supply_V: float | None = None
    p_gas_bar: float | None = None
    T_coil_degC: float | None = None      #: coil (head) temperature [deg C]
    n_engine_rpm: float | None = None
    t_inj_us: float | None = None


@dataclass(frozen=True)
class CylinderReport:
    """One cylinder's result of one engine cycle."""

    cylinder: int                        #: 1-based
    pattern: PulsePatternUs              #: pattern applied in this cycle
    w_open: float                        #: Eq. 16 energy at the opening (observer) [-]
    w_close: float                       #: Eq. 16 energy at the closing (observer) [-]
    w_open_true: float                   #: Eq. 15 energy from the true lift (emulator only) [-]
    w_close_true: float
    iter_open: int                       #: completed line minimisations since the last reinit
    iter_close: int
    state_open: OptimiserState
    state_close: OptimiserState
    reinit_reason_open: ReinitReason
    reinit_reason_close: ReinitReason
    coil_temp_est_C: float               #: Eq. 14 observer
    impact_velocity_open_m_s: float      #: first impact at the pole (true, emulator only)
    impact_velocity_close_m_s: float     #: first impact at the seat (true, emulator only)
    rebound_open_m: float = float("nan")   #: largest rebound off the pole after its first impact (true, emulator only) [m]
    rebound_close_m: float = float("nan")  #: largest rebound off the seat after its first impact (true, emulator only) [m]
    coil_temp_true_C: float = float("nan")  #: the plant's coil temperature (emulator only) [deg C]


@dataclass(frozen=True)
class EcuStatus:
    """ECU-wide state after one engine cycle."""

    mode: ControlMode
    u_supply_meas_V: float
    p_gas_meas_bar: float
    n_engine_rpm: float
    t_inj_us: float
    manual_override: tuple[bool, ...]    #: per cylinder
    safe_state: bool = False             #: Ecu.enter_safe_state active (table-only, optimisers frozen)


@dataclass(frozen=True)
class CycleReport:
    """Everything ``Ecu.step()`` returns for one engine cycle."""

    cycle: int
    t_s: float                           #: engine time at the start of the cycle [s]
    cylinders: tuple[CylinderReport, ...]  #: in firing order
    status: EcuStatus
    decisions: tuple[str, ...] = field(default=())  #: supervisor decisions taken this cycle
