"""The CAN contract of ``dbc/cng_injector.dbc`` as code: one implementation for both sides.

Everything a node on this bus must do with a frame, as ``dbc/README.md``
specifies it, and nothing else (no timing loop, no reaction to a frame):

- :func:`find_dbc` locates the DBC (argument, ``$CNG_INJECTOR_DBC``, this
  package's data, the repository's ``dbc/``); :func:`message_attr` reads a
  message attribute with the definition's default and enum labels resolved.
- :class:`Contract` loads it once with cantools (strict) into one
  :class:`MessageSpec` per message (E2E Data ID, ``E2EMaxDeltaCounter``,
  cycle, delay and timeout times in s, raw signal ranges) and checks that
  the value tables are exactly the enumerations of :mod:`cng_contract.enums`.
  :meth:`Contract.encode` encodes physical values and E2E-protects the frame;
  :meth:`Contract.decode` range-checks every raw value against the DBC
  ``[min|max]`` and its value table.
- :func:`e2e_protect` / :func:`e2e_check`: AUTOSAR E2E profile 1A (CRC in
  byte 0, alive counter in bits 8..11, Data ID mode "both") through
  ``autosar-e2e``. This module is the only one that calls that package; the
  computation is written out in ``dbc/README.md`` and checked against
  ``dbc/e2e_vectors.csv`` by an independent CRC in ``tests/test_dbc.py``.
- :class:`AliveCounter` is the receiver's alive-counter rule (step 4).
- :class:`Receiver` runs receive steps 1-5 (unknown id, length, CRC,
  counter, range) for the frames one node expects; step 6 (flood) and what a
  node does with an accepted frame are the node's own.

Where the two sides differ, they differ by a :class:`Policy` given to the
:class:`Contract`, not by a second implementation: the ECU
(:data:`ECU_POLICY`) clamps what it sends into the DBC range and reads
enumerations as raw integers; the bench (:data:`BENCH_POLICY`) raises
``ValueError`` (:class:`ContractError`) for a value the DBC cannot carry and
reads enumerations as their labels. Both count a rejected frame under the
reason :class:`Receiver` gives (:data:`REJECT_REASONS`).

It needs cantools and autosar-e2e only, so a bench client that imports it
runs against a real ECU without the emulator.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import can
import cantools
from e2e import p01

from .enums import ENUM_SIGNALS

#: Environment variable that overrides the DBC location.
DBC_ENV_VAR = "CNG_INJECTOR_DBC"
DBC_FILE_NAME = "cng_injector.dbc"

#: The E2E header signals (byte 0, bits 8..11) every message starts with.
E2E_SIGNALS = ("E2E_CRC", "E2E_Counter")
#: The alive counter runs 0..14; 15 is invalid in profile 1.
COUNTER_MODULUS = 15

#: Reject reasons in the receiver's order (dbc/README.md); the first that applies counts.
REJECT_REASONS = ("unknown_id", "length", "crc", "counter", "out_of_range", "flood")
#: ``ECU_RejectCounters`` signal of each reason.
REJECT_SIGNALS = {"RC_UnknownId": "unknown_id", "RC_Length": "length", "RC_Crc": "crc",
                  "RC_Counter": "counter", "RC_OutOfRange": "out_of_range", "RC_Flood": "flood"}


class ContractError(ValueError):
    """A value or a DBC that the contract cannot carry (names what and why)."""


def find_dbc(path: str | os.PathLike[str] | None = None) -> Path:
    """Locate the CAN contract.

    Order: ``path``; ``$CNG_INJECTOR_DBC``; ``cng_contract/data/cng_injector.dbc``
    (package data: a symlink to ``dbc/`` in the repository, the file itself in
    a wheel); ``<repo>/dbc/cng_injector.dbc``.

    :raises FileNotFoundError: naming every place tried.
    """
    candidates: list[Path] = []
    if path is not None:
        candidates.append(Path(path))
    elif os.environ.get(DBC_ENV_VAR):
        candidates.append(Path(os.environ[DBC_ENV_VAR]))
    else:
        here = Path(__file__).resolve().parent
        candidates += [here / "data" / DBC_FILE_NAME, here.parent / "dbc" / DBC_FILE_NAME]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise FileNotFoundError("CAN contract not found: " + ", ".join(str(c) for c in candidates))


def message_attr(db: Any, message: Any, name: str) -> Any:
    """Attribute ``name`` of ``message``, else the definition's default; enum labels resolved."""
    definition = db.dbc.attribute_definitions[name]
    attrs = message.dbc.attributes
    value = attrs[name].value if name in attrs else definition.default_value
    if definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


# ------------------------------------------------------------------------------- E2E

def e2e_protect(data: bytearray, data_id: int) -> None:
    """Fill the CRC (byte 0) of ``data`` in place; the counter is left as it is.

    Profile 1A, Data ID mode both: CRC-8, polynomial 0x1D, start 0x00, no
    final XOR, over Data ID low byte, Data ID high byte, bytes 1..7.
    """
    p01.e2e_p01_protect(data, data_id, data_id_mode=p01.E2E_P01_DATAID_BOTH,
                        increment_counter=False)


def e2e_check(data: bytes | bytearray, data_id: int) -> bool:
    """True if the CRC of ``data`` matches and its counter is not 15 (not the sequence)."""
    return p01.e2e_p01_check(bytearray(data), data_id, data_id_mode=p01.E2E_P01_DATAID_BOTH)


def e2e_counter(data: bytes | bytearray) -> int:
    """The alive counter of a frame (bits 8..11)."""
    return data[1] & 0x0F


class AliveCounter:
    """The receiver's alive-counter rule of dbc/README.md (step 4) for one id.

    ``delta = (counter - last) % 15`` must be in ``1..max_delta``; every
    CRC-valid frame becomes the new ``last`` (resynchronisation after one
    frame); after :meth:`reset` (start-up, or ``GenMsgTimeoutTime`` without a
    CRC-valid frame) the next frame is accepted as is.

    :param max_delta: the message's ``E2EMaxDeltaCounter``.
    """

    __slots__ = ("max_delta", "last")

    def __init__(self, max_delta: int):
        self.max_delta = max_delta
        self.last: int | None = None

    def reset(self) -> None:
        """Forget the last counter: the next CRC-valid frame is accepted as is."""
        self.last = None

    def accept(self, counter: int) -> bool:
        """Feed one CRC-valid frame's counter; True if it is in sequence."""
        last, self.last = self.last, counter
        if last is None:
            return True
        return 1 <= (counter - last) % COUNTER_MODULUS <= self.max_delta


# -------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class SignalSpec:
    """One signal: raw range from the DBC ``[min|max]`` and its value table."""

    name: str
    lo: int                                  #: raw minimum
    hi: int                                  #: raw maximum
    choices: Mapping[int, str] | None        #: raw value -> label, enums only
    signal: Any                              #: the cantools signal

    @property
    def initial(self) -> float:
        """Physical initial value (``GenSigStartValue``)."""
        return float(self.signal.raw_initial * self.signal.scale + self.signal.offset)

    def physical(self, raw: int) -> float:
        """Physical value of raw ``raw``."""
        return float(raw * self.signal.scale + self.signal.offset)


@dataclass(frozen=True)
class MessageSpec:
    """One DBC message with the attributes the E2E and timing rules need (times in s)."""

    message: Any
    name: str
    frame_id: int
    sender: str
    data_id: int
    max_delta: int
    send_type: str
    cycle_s: float             #: GenMsgCycleTime, 0 if none
    delay_s: float             #: GenMsgDelayTime, 0 if none
    timeout_s: float           #: GenMsgTimeoutTime, 0 if none
    emulator_only: bool
    signals: tuple[SignalSpec, ...]

    @property
    def min_spacing_s(self) -> float:
        """Receiver's flood limit: GenMsgDelayTime (event) or GenMsgCycleTime/4 (cyclic)."""
        if self.send_type == "Event":
            return self.delay_s
        return self.cycle_s / 4.0

    def signal(self, name: str) -> SignalSpec:
        """The spec of signal ``name`` (``KeyError`` if the message has none)."""
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name}")


def _signal_spec(s: Any) -> SignalSpec:
    lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
    hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
    choices = {int(k): str(v) for k, v in s.choices.items()} if s.choices else None
    return SignalSpec(s.name, lo, hi, choices, s)


def _message_spec(db: Any, m: Any) -> MessageSpec:
    return MessageSpec(
        message=m, name=m.name, frame_id=m.frame_id, sender=m.senders[0],
        data_id=int(message_attr(db, m, "E2EDataID")),
        max_delta=int(message_attr(db, m, "E2EMaxDeltaCounter")),
        send_type=str(m.send_type),
        cycle_s=(m.cycle_time or 0) / 1000.0,
        delay_s=float(message_attr(db, m, "GenMsgDelayTime")) / 1000.0,
        timeout_s=float(message_attr(db, m, "GenMsgTimeoutTime")) / 1000.0,
        emulator_only=message_attr(db, m, "EmulatorOnly") == "Yes",
        signals=tuple(_signal_spec(s) for s in m.signals))


# ---------------------------------------------------------------------------- policy

@dataclass(frozen=True)
class Policy:
    """What one side does where the contract leaves the choice to it.

    :param clamp: encoding a value outside the DBC range clamps it into the
        range (NaN becomes the initial value) instead of raising
        :class:`ContractError`.
    :param labels: decoding gives enumerations as their DBC labels (``str``)
        instead of raw integers.
    """

    clamp: bool
    labels: bool


#: The ECU: what it sends is clamped into range (it must keep sending); enums raw.
ECU_POLICY = Policy(clamp=True, labels=False)
#: The bench: a request the DBC cannot carry is an error for the caller; enums as labels.
BENCH_POLICY = Policy(clamp=False, labels=True)


class Contract:
    """The DBC loaded once (cantools strict), its message specs, codec and E2E.

    :param path: explicit DBC, else :func:`find_dbc`.
    :param policy: the side's :class:`Policy` (default :data:`BENCH_POLICY`).
    :raises ContractError: the DBC's value tables differ from :mod:`cng_contract.enums`.
    """

    def __init__(self, path: str | os.PathLike[str] | None = None, *,
                 policy: Policy = BENCH_POLICY):
        self.path = find_dbc(path)
        self.policy = policy
        db = cantools.database.load_file(str(self.path), strict=True)
        if not isinstance(db, cantools.database.can.Database) or db.dbc is None:
            raise ContractError(f"{self.path}: not a DBC file")
        self.db = db
        attributes = db.dbc.attributes
        self.protocol_version = int(attributes["ProtocolVersion"].value)
        #: bit rate of the bus [bit/s] (``BA_ "Baudrate"``)
        self.bitrate = int(attributes["Baudrate"].value)
        self.by_id: dict[int, MessageSpec] = {}
        self.by_name: dict[str, MessageSpec] = {}
        for m in self.db.messages:
            spec = _message_spec(self.db, m)
            self.by_id[m.frame_id] = spec
            self.by_name[m.name] = spec
        self._check_enums()

    def _check_enums(self) -> None:
        for enum, signals in ENUM_SIGNALS.items():
            want = {int(member): member.label for member in enum}
            for message, signal in signals:
                have = self.by_name[message].signal(signal).choices
                if have != want:
                    raise ContractError(f"{self.path}: value table of {message}.{signal} is "
                                        f"{have}, cng_contract.enums.{enum.__name__} {want}")

    # ---------------------------------------------------------------- encode

    def initial_values(self, name: str) -> dict[str, float]:
        """Physical initial values of the non-multiplexed payload signals of ``name``."""
        return {s.name: s.initial for s in self.by_name[name].signals
                if s.name not in E2E_SIGNALS and not s.signal.multiplexer_ids}

    def encode(self, name: str, values: Mapping[str, Any], counter: int) -> bytes:
        """Encode physical ``values`` of message ``name`` and E2E-protect them with ``counter``.

        Signals not given get their DBC initial value; of a multiplexed
        message give the multiplexer and that page's signals. Enumerations
        take a label or a raw value. A value outside the DBC range is clamped
        or raises by the :class:`Policy`; an unknown signal, label or table
        value always raises :class:`ContractError`.
        """
        spec = self.by_name[name]
        unknown = set(values) - {s.name for s in spec.signals} - set(E2E_SIGNALS)
        if unknown:
            raise ContractError(f"{name} has no signal(s) {sorted(unknown)}")
        if not 0 <= counter < COUNTER_MODULUS:
            raise ContractError(f"{name}: alive counter {counter} outside 0..14")
        full: dict[str, Any] = {}
        for s in spec.signals:
            if s.name in E2E_SIGNALS:
                continue
            if s.name in values:
                full[s.name] = self._encodable(name, s, values[s.name])
            elif not s.signal.multiplexer_ids:
                full[s.name] = s.initial
        full["E2E_CRC"], full["E2E_Counter"] = 0, counter
        try:
            data = bytearray(spec.message.encode(full, scaling=True, strict=True))
        except (cantools.database.EncodeError, KeyError, ValueError) as exc:
            raise ContractError(f"{name}: {exc}") from None
        e2e_protect(data, spec.data_id)
        return bytes(data)

    def _encodable(self, message: str, s: SignalSpec, value: Any) -> float | int:
        """``value`` of signal ``s`` as cantools encodes it (policy applied)."""
        if s.choices is not None:
            raw = _enum_raw(s, value)
            if raw is None:
                raise ContractError(f"{message}.{s.name} must be one of "
                                    f"{sorted(s.choices.values())}, not {value!r}")
            return raw
        v = float(value)
        sig = s.signal
        if sig.minimum <= v <= sig.maximum:
            return v
        if not self.policy.clamp:
            raise ContractError(f"{message}.{s.name} = {v:g} outside "
                                f"[{sig.minimum:g}, {sig.maximum:g}] {sig.unit or ''}".rstrip())
        if math.isnan(v):
            return s.initial
        return min(max(v, sig.minimum), sig.maximum)

    # ---------------------------------------------------------------- decode

    def decode(self, spec: MessageSpec, data: bytes) -> tuple[dict[str, Any] | None, str]:
        """Decode ``data``; ``(None, why)`` if a raw value is outside its range or table.

        Physical values; enumerations as labels or raw integers by the
        :class:`Policy`. Only the signals of the frame's multiplexer page.
        """
        try:
            raw = spec.message.decode(data, decode_choices=False, scaling=False)
        except cantools.database.DecodeError as exc:
            return None, f"not decodable: {exc}"
        out: dict[str, Any] = {}
        for s in spec.signals:
            if s.name not in raw:
                continue  # other multiplexer page
            r = int(raw[s.name])
            if r < s.lo or r > s.hi:
                return None, f"{s.name} raw {r} outside [{s.lo}, {s.hi}]"
            if s.choices is None:
                out[s.name] = s.physical(r)
            elif r not in s.choices:
                return None, f"{s.name} raw {r} not in its value table"
            else:
                out[s.name] = s.choices[r] if self.policy.labels else r
        return out, ""

    def decode_raw(self, spec: MessageSpec, data: bytes) -> dict[str, int]:
        """Raw integer values, unchecked (e.g. the sequence number of a bad command)."""
        raw = spec.message.decode(data, decode_choices=False, scaling=False)
        return {k: int(v) for k, v in raw.items()}


def _enum_raw(s: SignalSpec, value: Any) -> int | None:
    """Raw value of a label or raw ``value`` of enum signal ``s``, None if not in its table."""
    assert s.choices is not None
    if isinstance(value, str):
        return next((raw for raw, label in s.choices.items() if label == value), None)
    raw = int(value)
    return raw if raw in s.choices else None


# --------------------------------------------------------------------------- receive

@dataclass(frozen=True)
class Received:
    """The verdict on one received frame: ``reason`` None = accepted (then ``values``)."""

    spec: MessageSpec | None
    reason: str | None
    why: str = ""
    values: dict[str, Any] | None = None


class _RxState:
    __slots__ = ("counter", "last_valid")

    def __init__(self, max_delta: int):
        self.counter = AliveCounter(max_delta)
        self.last_valid: float | None = None      #: clock of the last CRC-valid frame


class Receiver:
    """Receive steps 1-5 of dbc/README.md for the frames sent by ``sender``.

    One :class:`AliveCounter` per id, reset after the message's
    ``GenMsgTimeoutTime`` without a CRC-valid frame (judged with the caller's
    clock ``now`` in s).

    :param contract: the loaded :class:`Contract` (its policy decodes).
    :param sender: the node whose frames this receiver accepts (``"BENCH"`` on the ECU).
    """

    def __init__(self, contract: Contract, sender: str):
        self.contract = contract
        self.sender = sender
        self._rx = {spec.frame_id: _RxState(spec.max_delta)
                    for spec in contract.by_id.values() if spec.sender == sender}

    @property
    def frame_ids(self) -> frozenset[int]:
        """The ids this receiver accepts."""
        return frozenset(self._rx)

    def reset(self) -> None:
        """Forget every id's alive counter (the peer restarted or the bus was
        re-opened): the next CRC-valid frame of each id is accepted as is."""
        for rx in self._rx.values():
            rx.counter.reset()
            rx.last_valid = None

    def check(self, msg: can.Message, now: float) -> Received:
        """Judge ``msg``: the first reason that applies, or accepted with its values."""
        rx = self._rx.get(msg.arbitration_id)
        spec = self.contract.by_id.get(msg.arbitration_id)
        if (rx is None or spec is None or msg.is_extended_id or msg.is_remote_frame
                or msg.is_fd or msg.is_error_frame):
            return Received(spec, "unknown_id", f"not a {self.sender} frame of the DBC")
        data = bytes(msg.data)
        if msg.dlc != 8 or len(data) != 8:
            return Received(spec, "length", f"DLC {msg.dlc}")
        if rx.last_valid is not None and spec.timeout_s > 0 and now - rx.last_valid > spec.timeout_s:
            rx.counter.reset()
        if not e2e_check(data, spec.data_id):
            return Received(spec, "crc", "E2E check failed")
        rx.last_valid = now
        counter = e2e_counter(data)
        if not rx.counter.accept(counter):
            return Received(spec, "counter", f"alive counter {counter}")
        values, why = self.contract.decode(spec, data)
        if values is None:
            return Received(spec, "out_of_range", why)
        return Received(spec, None, values=values)
