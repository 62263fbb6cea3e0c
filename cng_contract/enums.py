"""The enumerations of ``dbc/cng_injector.dbc``, one Python name per value table.

A member's value is the raw signal value, its name the DBC label in upper
case (``OptimiserState.ONE_D`` is raw 6, label ``one_d``), so nothing is
translated by hand. The classes are written out (not built at run time) so
that type checkers and readers see the members; :data:`ENUM_SIGNALS` names
the DBC signals each one must equal, and
:class:`cng_contract.contract.Contract` refuses a DBC whose value tables
differ (``ContractError``), which ``tests/test_dbc.py`` also checks. Importing
this module does not read the DBC.
"""

from __future__ import annotations

from enum import IntEnum


class DbcEnum(IntEnum):
    """An IntEnum whose members are the labels of one DBC value table."""

    @property
    def label(self) -> str:
        """The DBC label (``VAL_`` text) of this value."""
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> DbcEnum:
        """The member with DBC label ``label``; ``ValueError`` naming the choices."""
        try:
            return cls[label.upper()]
        except KeyError:
            raise ValueError(f"{cls.__name__} must be one of "
                             f"{[m.label for m in cls]}, not {label!r}") from None


class ControlMode(DbcEnum):
    """Control mode commanded by the bench (``CMD_Mode``)."""

    OFF = 0              #: no brake pulses
    CLOSED_LOOP_2D = 1   #: DFP in (t_p, t_b), the paper's section 5.2
    CLOSED_LOOP_1D = 2   #: position only, width fixed (end of section 5.2)
    TABLE_ONLY = 3       #: base values from the look-up table, no optimisation


class StatusMode(DbcEnum):
    """Mode reported by the ECU (``ST_Mode``): a :class:`ControlMode` or ``mixed``
    (some cylinder under a manual override)."""

    OFF = 0
    CLOSED_LOOP_2D = 1
    CLOSED_LOOP_1D = 2
    TABLE_ONLY = 3
    MIXED = 4


class OptimiserState(DbcEnum):
    """Optimiser state per stop (``OptState_open`` / ``OptState_close``)."""

    IDLE = 0
    PRE_INIT = 1
    GRADIENT = 2
    LINE_SEARCH = 3
    CONVERGED = 4
    REINIT = 5
    ONE_D = 6
    TABLE_ONLY = 7
    OFF = 8
    MANUAL = 9


class ReinitReason(DbcEnum):
    """Why an optimiser was last (re)initialised (``ReinitReason_open`` / ``_close``)."""

    NONE = 0
    STARTUP = 1
    SUPPLY_VOLTAGE = 2
    GAS_PRESSURE = 3
    COIL_TEMPERATURE = 4
    ENGINE_SPEED = 5
    BENCH_REQUEST = 6
    FAULT = 7


class EcuState(DbcEnum):
    """``ST_EcuState``."""

    INIT = 0
    RUNNING = 1
    DEGRADED = 2
    SAFE_STATE = 3


class AckResult(DbcEnum):
    """``ST_CmdAckResult``: the ECU's answer to the last ``BENCH_Command``."""

    NONE = 0
    ACCEPTED = 1
    REJECTED_INVALID = 2
    REJECTED_STATE = 3


class CommandAction(DbcEnum):
    """``CMD_Action``."""

    NONE = 0
    REINIT = 1
    SET_MODE = 2
    CLEAR_FAULTS = 3
    SET_STRATEGY = 4     #: since the same ProtocolVersion 1; an older ECU rejects it


class SearchStrategy(DbcEnum):
    """``CMD_Strategy``: the search strategy commanded by ``set_strategy``.

    The labels are the names of the ECU's strategy registry
    (``ecu_emulator.controller.strategies.STRATEGIES``, in its order); the
    emulator refuses to start on a contract whose table differs from it.
    A raw value never changes meaning: a new strategy gets the next value.
    """

    DFP = 0
    BAYES = 1
    NELDER_MEAD = 2
    SPSA = 3


class StatusStrategy(DbcEnum):
    """``OptStrategy`` (in ``ECU_CoilTemp``): a :class:`SearchStrategy`, or
    ``mixed`` when the optimisers do not all run the same one."""

    DFP = 0
    BAYES = 1
    NELDER_MEAD = 2
    SPSA = 3
    MIXED = 4


class CommandStop(DbcEnum):
    """``CMD_Stop``: which stop a command applies to."""

    BOTH = 0
    OPENING = 1
    CLOSING = 2


#: Each enumeration and the (message, signal) pairs whose value table it is.
ENUM_SIGNALS: dict[type[DbcEnum], tuple[tuple[str, str], ...]] = {
    ControlMode: (("BENCH_Command", "CMD_Mode"),),
    StatusMode: (("ECU_Status", "ST_Mode"),),
    OptimiserState: (("ECU_OptimiserState", "OptState_open"),
                     ("ECU_OptimiserState", "OptState_close")),
    ReinitReason: (("ECU_OptimiserState", "ReinitReason_open"),
                   ("ECU_OptimiserState", "ReinitReason_close")),
    EcuState: (("ECU_Status", "ST_EcuState"),),
    AckResult: (("ECU_Status", "ST_CmdAckResult"),),
    CommandAction: (("BENCH_Command", "CMD_Action"),),
    CommandStop: (("BENCH_Command", "CMD_Stop"),),
    SearchStrategy: (("BENCH_Command", "CMD_Strategy"),),
    StatusStrategy: (("ECU_CoilTemp", "OptStrategy"),),
}
