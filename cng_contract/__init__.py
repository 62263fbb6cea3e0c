"""The CAN contract of ``dbc/cng_injector.dbc``, shared by the ECU and the bench.

:mod:`cng_contract.contract` is the codec, E2E and receive rules;
:mod:`cng_contract.enums` the value tables as enumerations. The DBC itself
ships as this package's data (``cng_contract/data/cng_injector.dbc``). Only
cantools, autosar-e2e and python-can are needed: the bench imports this and
nothing of the emulator.
"""

from .contract import (
    BENCH_POLICY,
    DBC_ENV_VAR,
    DBC_FILE_NAME,
    E2E_SIGNALS,
    ECU_POLICY,
    REJECT_REASONS,
    REJECT_SIGNALS,
    AliveCounter,
    Contract,
    ContractError,
    MessageSpec,
    Policy,
    Received,
    Receiver,
    SignalSpec,
    e2e_check,
    e2e_counter,
    e2e_protect,
    find_dbc,
    message_attr,
)
from .enums import (
    AckResult,
    CommandAction,
    CommandStop,
    ControlMode,
    DbcEnum,
    EcuState,
    OptimiserState,
    ReinitReason,
    SearchStrategy,
    StatusMode,
    StatusStrategy,
)

__all__ = [
    "BENCH_POLICY", "DBC_ENV_VAR", "DBC_FILE_NAME", "E2E_SIGNALS", "ECU_POLICY", "REJECT_REASONS",
    "REJECT_SIGNALS", "AckResult", "AliveCounter", "CommandAction", "CommandStop", "Contract",
    "ContractError", "ControlMode", "DbcEnum", "EcuState", "MessageSpec", "OptimiserState",
    "Policy", "Received", "Receiver", "ReinitReason", "SearchStrategy", "SignalSpec", "StatusMode",
    "StatusStrategy", "e2e_check", "e2e_counter", "e2e_protect", "find_dbc", "message_attr",
]
