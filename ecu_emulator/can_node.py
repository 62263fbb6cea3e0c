"""The ECU behind a python-can bus: DBC codec, E2E, receive checks, schedules.

:class:`CanNode` binds one :class:`ecu_emulator.ecu.Ecu` to one python-can
:class:`can.BusABC` through ``dbc/cng_injector.dbc`` (loaded once with
cantools; nothing is encoded by hand) and the E2E convention of
``dbc/README.md`` (AUTOSAR Profile 1A via ``autosar-e2e``).

Receive path (bench -> ECU), per frame, in the order of dbc/README.md; a
rejected frame is counted once, under the first reason that applies:

1. ``unknown_id``: not a BENCH_* frame of the DBC, or extended, remote, FD or
   error frame;
2. ``length``: DLC != 8;
3. ``crc``: ``e2e_p01_check`` fails (CRC mismatch or counter 15);
4. ``counter``: alive counter repeated or jumped by more than
   ``E2EMaxDeltaCounter`` (every CRC-valid frame resynchronises; the first
   frame after start or after ``GenMsgTimeoutTime`` without a CRC-valid
   frame of that id is accepted as is);
5. ``out_of_range``: a raw value outside the DBC ``[min|max]`` or not in its
   value table. Also counted here: values the ECU itself refuses
   (``Ecu.set_operating_point`` raising ``ValueError``) and manual patterns
   outside the safe limits (``UnsafePatternError``);
6. ``flood``: an event frame sooner than ``GenMsgDelayTime`` after the
   previous accepted one, or a cyclic frame sooner than
   ``GenMsgCycleTime / 4`` (measured between the interfaces' receive
   timestamps, so frames that queued up during a long engine cycle keep their
   real spacing).

Reactions (the documented behaviour of this ECU):

- ``BENCH_OpPointEngine`` / ``BENCH_OpPointEnv``: applied between two
  engine cycles with ``Ecu.set_operating_point`` when a value changed. An
  engine speed or injection duration of 0 stops the engine: no cycles and no
  per-injection frames until both are non-zero again (the cyclic frames go on).
  Missing for ``GenMsgTimeoutTime`` after having been received once: last
  values kept, ``ST_F_OpPointTimeout``. Before the first one the ECU runs the
  Ecu's own default operating point and reports ``ST_EcuState = init``.
- ``BENCH_Command``: executed at once, acknowledged in ``ECU_Status``
  (``ST_CmdAckSeqNo`` = ``CMD_SeqNo``, ``ST_CmdAckResult``), and
  ``ECU_Status`` is sent at once (at most one extra per ``GenMsgDelayTime``).
  A command frame that passes the E2E check but carries an out-of-range value
  is counted (``out_of_range``) *and* acknowledged ``rejected_invalid``.
  ``set_mode`` applies to all cylinders and both stops (``CMD_Target`` must be
  ``all`` and ``CMD_Stop`` ``both``, else ``rejected_invalid``).
  ``set_strategy`` applies to the cylinder(s) and stop(s) of ``CMD_Target`` /
  ``CMD_Stop``, like ``reinit``: each optimiser is its own search, so one
  cylinder or stop may try another strategy beside the rest on the same
  bench (``Ecu.set_strategy``: fresh optimisers of ``CMD_Strategy``'s kind,
  restarted from the table, reason ``bench_request``). A strategy whose
  libraries are not loaded yet (scikit-learn for ``bayes``, about 1 s) is
  acknowledged ``accepted`` at once and switched between two engine cycles
  once they are, in the order received (the report's ``OptStrategy`` shows
  when); a switch still waiting when the safe state begins is made once it
  ends. A
  ``CMD_Strategy`` outside its value table is ``out_of_range`` and
  ``rejected_invalid`` as above. In safe state ``reinit``, ``set_mode`` and ``set_strategy`` are
  ``rejected_state``; ``none`` and ``clear_faults`` are always accepted.
- ``BENCH_ManualPattern`` has no sequence number, so its result is
  acknowledged through the next ``BENCH_Command``: a command with
  ``CMD_Action = none`` is acknowledged with the result of the latest
  ``BENCH_ManualPattern`` received since the previous command (``accepted``,
  ``rejected_invalid`` when the pattern is outside the ECU's safe limits, or
  ``rejected_state`` in safe state), or ``accepted`` if there was none. The
  bench sends the pattern and then such a "fence" command. A pattern outside
  the safe limits is never applied (the Ecu refuses it; the frame is counted
  under ``out_of_range``).
- ``BENCH_Heartbeat``: none accepted for ``GenMsgTimeoutTime`` (500 ms; also
  counted from start-up) -> ``ST_F_HeartbeatLost``, ``Ecu.enter_safe_state``
  (manual overrides dropped, brake pulses from the table only, the engine keeps
  running). ``HB_ProtocolVersion`` other than the DBC's ``ProtocolVersion`` ->
  ``ST_F_ProtocolMismatch`` and the same safe state. The first accepted
  heartbeat with the right version -> ``Ecu.leave_safe_state`` (the Ecu
  restarts the optimisers from the table, reason ``fault``). Timeouts are
  judged only after every frame already received has been handled, so a long
  engine cycle on a loaded host is not mistaken for a silent bench.

Transmit path (ECU -> bench): after every engine cycle the four per-injection
frames per cylinder in firing order (``ECU_PulsePattern``, ``ECU_Energy``,
``ECU_EnergyTrue`` unless disabled, ``ECU_OptimiserState``); ``ECU_Status``,
``ECU_CoilTemp`` (with ``OptStrategy``, the ``Ecu.strategy``) and
``ECU_RejectCounters`` (pages alternating) on their
``GenMsgCycleTime`` in *emulated* engine time (in fast mode one engine cycle
may span several cycle times: each message is then sent once, never in a
burst), and at least once per ``GenMsgCycleTime`` of the bench-facing clock
when the emulation runs slower than real time. Values are clamped to the DBC
range before encoding (energies above 1 and NaN are sent as 1, iterations
saturate at 255, ``EngineCycle`` wraps at 65536). A failed send (e.g. ENOBUFS)
is counted in ``stats.tx_errors`` and logged, and the node goes on.

Two time bases: the emulated engine time (cycle clock, transmit schedules) and
the bench-facing ``clock`` (receive timeouts, flood spacing, "within the last
1 s" flags, acknowledge spacing), wall-clock ``time.monotonic`` by default
because the bench lives in wall-clock time even when the engine runs faster.
Tests pass ``clock="emulated"`` and drive the node with :meth:`CanNode.advance`
and :meth:`CanNode.poll_once`, without sleeping.

The node is single-threaded: :meth:`CanNode.run` is the only loop, and it
calls the same ``poll_once``/``advance`` the tests call.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import can

from cng_contract import (
    DBC_ENV_VAR,
    DBC_FILE_NAME,
    ECU_POLICY,
    REJECT_REASONS,
    AckResult,
    CommandAction,
    CommandStop,
    Contract,
    EcuState,
    ContractError,
    MessageSpec,
    Receiver,
    SearchStrategy,
    StatusMode,
    find_dbc,
)

from .controller.strategies import STRATEGIES, libraries_ready
from .ecu_types import (
    ControlMode,
    CycleReport,
    OperatingPointCommand,
    PulsePatternUs,
    UnsafePatternError,
)

__all__ = ["DBC_ENV_VAR", "DBC_FILE_NAME", "REJECT_REASONS", "CanNode", "DbcContract",
           "NodeStats", "find_dbc"]

log = logging.getLogger(__name__)

# ST_F_* flags that make the ECU "degraded" (control continues).
_FAULT_FLAGS = ("CrcError", "CounterError", "FrameRejected", "OpPointTimeout", "Overrun")
_FLAG_NAMES = ("HeartbeatLost", "CrcError", "CounterError", "FrameRejected",
               "OpPointTimeout", "ProtocolMismatch", "ManualOverride", "Overrun")


class DbcContract(Contract):
    """The contract with the ECU's policy: what it sends is clamped into the DBC
    range, enumerations are read as raw integers (:data:`cng_contract.ECU_POLICY`)."""

    def __init__(self, path: str | os.PathLike[str] | None = None):
        super().__init__(path, policy=ECU_POLICY)


# ------------------------------------------------------------------------- the node

@dataclass
class _FloodState:
    """Receive step 6 (flood) for one id; steps 1-5 are the contract's :class:`Receiver`."""

    last_accepted: float | None = None    #: receive time of the last accepted frame
    last_accepted_now: float | None = None  #: clock of the last accepted frame


@dataclass
class NodeStats:
    """Counts since start (not reset by clear_faults)."""

    cycles: int = 0
    frames_rx: int = 0
    frames_accepted: int = 0
    frames_tx: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    overruns: int = 0
    commands: int = 0
    safe_state_entries: int = 0
    rejected_total: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))


class CanNode:
    """One emulated ECU on one python-can bus.

    :param ecu: the :class:`ecu_emulator.ecu.Ecu` (anything with its API).
    :param bus: an open python-can bus; the node does not own it (see :meth:`close`).
    :param dbc_path: explicit DBC, else :func:`find_dbc`.
    :param clock: bench-facing time base in s (receive supervision), default
        ``time.monotonic``; ``"emulated"`` uses the emulated engine time (tests).
    :param send_true_energy: send ``ECU_EnergyTrue`` (emulator only).
    :param idle_tick_s: emulated time step while the engine is stopped [s].
    :param max_frames_per_poll: receive at most this many frames per poll, so
        that a flood cannot stall the engine cycles.
    """

    def __init__(self, ecu: Any, bus: can.BusABC, *, dbc_path: str | os.PathLike[str] | None = None,
                 contract: DbcContract | None = None,
                 clock: Callable[[], float] | str = time.monotonic,
                 send_true_energy: bool = True, idle_tick_s: float = 0.01,
                 max_frames_per_poll: int = 5000, flag_hold_s: float = 1.0):
        self.ecu = ecu
        self.bus = bus
        self.contract = contract or DbcContract(dbc_path)
        c = self.contract
        self._emulated = clock == "emulated"
        if isinstance(clock, str) and not self._emulated:
            raise ValueError(f"clock must be a callable or 'emulated', not {clock!r}")
        self._clock_fn: Callable[[], float] | None = None if isinstance(clock, str) else clock
        self.send_true_energy = send_true_energy
        self.idle_tick_s = idle_tick_s
        self.max_frames_per_poll = max_frames_per_poll
        self.flag_hold_s = flag_hold_s
        self.n_cylinders = int(ecu.n_cylinders)

        self._t_emu = 0.0
        _check_strategy_table()
        self._receiver = Receiver(c, "BENCH")
        self._flood = {fid: _FloodState() for fid in self._receiver.frame_ids}
        self._tx_counter = {spec.frame_id: 0 for spec in c.by_id.values() if spec.sender == "ECU"}
        self._cyclic = [c.by_name[n] for n in ("ECU_Status", "ECU_CoilTemp", "ECU_RejectCounters")]
        self._next_due = {spec.name: 0.0 for spec in self._cyclic}
        self._last_cyclic: dict[str, float] = {}   # bench clock of the last cyclic send
        self._rc_page = 0

        self.counters: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.stats = NodeStats()
        self._flag_time: dict[str, float] = {}         # last occurrence of event flags
        t0 = self.now()
        self._hb_spec = c.by_name["BENCH_Heartbeat"]
        self._hb_last: float = t0   # the timeout counts from start-up
        self._hb_seen = False
        self.heartbeat_lost = False
        self.protocol_mismatch = False
        self.in_safe_state = False
        self._op_last: dict[int, float] = {}            # op-point frame id -> clock of last accept
        self._op_seen = False
        self._op_timeout = False
        self._op_applied: dict[str, float] = {}
        self._engine_stopped = False

        self._ack_seq = 0
        self._ack_result = AckResult.NONE
        #: accepted set_strategy commands waiting for their libraries (name, cylinder, stop)
        self._strategy_queue: deque[tuple[str, int | None, str | None]] = deque()
        self._ack_pending = False
        self._last_event_status: float | None = None
        self._manual_result: AckResult | None = None
        self._manual = [False] * self.n_cylinders
        self._mode = ControlMode(getattr(ecu, "mode", ControlMode.CLOSED_LOOP_2D))
        self._last_report: CycleReport | None = None
        self._coil_by_cyl: dict[int, float] = {}
        self._first_reject_logged: set[str] = set()
        self._dispatch = {
            c.by_name["BENCH_Command"].frame_id: self._on_command,
            c.by_name["BENCH_Heartbeat"].frame_id: self._on_heartbeat,
            c.by_name["BENCH_ManualPattern"].frame_id: self._on_manual_pattern,
            c.by_name["BENCH_OpPointEngine"].frame_id: self._on_op_point,
            c.by_name["BENCH_OpPointEnv"].frame_id: self._on_op_point,
        }
        if set(self._dispatch) != self._receiver.frame_ids:
            raise ValueError(f"{c.path}: BENCH frames this node does not handle: "
                             f"{sorted(self._receiver.frame_ids - set(self._dispatch))}")

    # ------------------------------------------------------------------ time

    @property
    def emulated_time_s(self) -> float:
        """Emulated engine time at the end of the last tick [s]."""
        return self._t_emu

    def now(self) -> float:
        """Bench-facing clock [s]."""
        return self._t_emu if self._clock_fn is None else self._clock_fn()

    @property
    def engine_running(self) -> bool:
        """False while the bench commands engine speed or injection duration 0."""
        return not self._engine_stopped

    # ------------------------------------------------------------- public API

    def poll_once(self) -> int:
        """Process every frame already received (non-blocking), supervise, send what is due.

        Returns the number of frames received.
        """
        n = 0
        while n < self.max_frames_per_poll:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._rx_failed(exc)
                break
            if msg is None:
                break
            n += 1
            self.handle_frame(msg)
        self._supervise()
        self._service_tx()
        return n

    def advance(self, n_cycles: int = 1) -> list[CycleReport]:
        """Run ``n_cycles`` ticks now: each polls, then runs one engine cycle (or one
        idle tick while the engine is stopped) and sends its frames. No waiting."""
        reports = []
        for _ in range(n_cycles):
            self.poll_once()
            report = self._tick()
            if report is not None:
                reports.append(report)
            self.poll_once()   # drain what arrived during the cycle before judging timeouts
        return reports

    def run(self, stop_event: threading.Event, *, speed: float | None = 1.0,
            max_cycles: int | None = None, max_duration_s: float | None = None,
            on_cycle: Callable[[CycleReport], None] | None = None) -> NodeStats:
        """Run until ``stop_event`` is set (or ``max_cycles`` engine cycles, or
        ``max_duration_s`` wall-clock seconds).

        ``speed``: emulated seconds per wall-clock second (1.0 = real time: cycles
        follow engine speed); ``None`` = as fast as possible. While the engine is
        stopped, time runs at ``speed`` (real time if ``None``). A cycle computed
        more than one cycle late sets ``ST_F_Overrun`` and the schedule restarts
        from now (no catching up). Between cycles the node blocks in ``bus.recv``,
        so bench frames are handled as they arrive.
        """
        if speed is not None and not speed > 0:
            raise ValueError("speed must be > 0 or None")
        wall0 = time.monotonic()
        anchor: tuple[float, float] | None = None   # (wall, emulated) of the schedule
        cycles0 = self.stats.cycles
        first_tick = True
        while not stop_event.is_set():
            if max_cycles is not None and self.stats.cycles - cycles0 >= max_cycles:
                break
            if max_duration_s is not None and time.monotonic() - wall0 >= max_duration_s:
                break
            dt = self._next_tick_dt()
            pace = speed if speed is not None else (1.0 if self._engine_stopped else None)
            if pace is None:
                anchor = None
                self.poll_once()
            else:
                if anchor is None:
                    anchor = (time.monotonic(), self._t_emu)
                target = anchor[0] + (self._t_emu + dt - anchor[1]) / pace
                self._wait_until(target, anchor, pace, self._t_emu + dt, stop_event)
                if stop_event.is_set():
                    break
                late = time.monotonic() - target
                if speed is not None and late > dt / pace:
                    self.stats.overruns += 1
                    self._flag("Overrun")
                    log.warning("overrun: cycle %.1f ms late; schedule restarted", late * 1e3)
                    anchor = (time.monotonic(), self._t_emu + dt)
            t_step = time.monotonic()
            report = self._tick()
            if first_tick and anchor is not None:
                # the first engine cycle includes JIT warm-up: not an overrun
                first_tick = False
                anchor = (anchor[0] + time.monotonic() - t_step, anchor[1])
            if report is not None and on_cycle is not None:
                on_cycle(report)
            # Drain what arrived during the cycle BEFORE judging timeouts: a long
            # cycle (a loaded host) must not look like a silent bench.
            self.poll_once()
            if pace is None:
                time.sleep(0)   # let in-process bench / remote-server threads have the GIL
        return self.stats

    def _wait_until(self, target: float, anchor: tuple[float, float], pace: float,
                    t_end: float, stop_event: threading.Event) -> None:
        """Handle bench frames as they come until wall-clock ``target``; meanwhile send
        the cyclic frames due at the interpolated emulated time (slow cycles)."""
        while not stop_event.is_set():
            remaining = target - time.monotonic()
            if remaining <= 0:
                return
            try:
                msg = self.bus.recv(timeout=min(remaining, 0.02))
            except (can.CanError, OSError) as exc:
                self._rx_failed(exc)
                time.sleep(min(max(remaining, 0.0), 0.02))
                msg = None
            if msg is not None:
                self.handle_frame(msg)
            self.poll_once()
            t_now = anchor[1] + (time.monotonic() - anchor[0]) * pace
            self._service_tx(min(t_now, t_end))

    def close(self) -> None:
        """Nothing to release: the caller owns the bus (kept for symmetry with clients)."""

    # ------------------------------------------------------------- state view

    @property
    def ecu_state(self) -> EcuState:
        """ST_EcuState raw value."""
        if self.heartbeat_lost or self.protocol_mismatch:
            return EcuState.SAFE_STATE
        if not self._op_seen:
            return EcuState.INIT
        flags = self.flags()
        if any(flags[f] for f in _FAULT_FLAGS):
            return EcuState.DEGRADED
        return EcuState.RUNNING

    def flags(self) -> dict[str, bool]:
        """The ST_F_* flags (without prefix) as they would be sent now."""
        now = self.now()
        held = {k: (now - t) <= self.flag_hold_s for k, t in self._flag_time.items()}
        return {
            "HeartbeatLost": self.heartbeat_lost,
            "CrcError": held.get("CrcError", False),
            "CounterError": held.get("CounterError", False),
            "FrameRejected": held.get("FrameRejected", False),
            "OpPointTimeout": self._op_timeout,
            "ProtocolMismatch": self.protocol_mismatch,
            "ManualOverride": any(self._manual),
            "Overrun": held.get("Overrun", False),
        }

    # --------------------------------------------------------------- receive

    def handle_frame(self, msg: can.Message) -> str | None:
        """Check and apply one received frame. Returns the reject reason or None."""
        self.stats.frames_rx += 1
        now = self.now()
        verdict = self._receiver.check(msg, now)
        spec = verdict.spec
        if verdict.reason is not None:
            reason = self._reject(verdict.reason, msg, verdict.why)
            if reason == "out_of_range" and spec is not None and spec.name == "BENCH_Command":
                # Still acknowledge, so that the bench gets a clear "rejected".
                seq = self.contract.decode_raw(spec, bytes(msg.data))["CMD_SeqNo"]
                self._ack(seq, AckResult.REJECTED_INVALID)
            return reason
        assert spec is not None and verdict.values is not None
        flooded = self._flooded(spec, msg, now)
        if flooded:
            return self._reject("flood", msg, flooded)
        self.stats.frames_accepted += 1
        return self._dispatch[msg.arbitration_id](spec, verdict.values, now)

    def _flooded(self, spec: MessageSpec, msg: can.Message, now: float) -> str:
        """Receive step 6: why ``msg`` came too soon after the previous accepted
        frame of its id, or "" (then it counts as the new previous)."""
        state = self._flood[spec.frame_id]
        t_frame = self._frame_time(msg, now)
        if state.last_accepted is not None:
            spacing = t_frame - state.last_accepted
            if spacing < 0 or spacing > 60.0:     # receive clock stepped: trust our own clock
                spacing = now - (state.last_accepted_now or now)
            if spacing < spec.min_spacing_s - 1e-9:
                return f"{spacing * 1e3:.1f} ms after the previous"
        state.last_accepted = t_frame
        state.last_accepted_now = now
        return ""

    def _rx_failed(self, exc: Exception) -> None:
        self.stats.rx_errors += 1
        if self.stats.rx_errors == 1 or self.stats.rx_errors % 1000 == 0:
            log.error("receive failed (%d so far): %s", self.stats.rx_errors, exc)

    def _frame_time(self, msg: can.Message, now: float) -> float:
        """Receive time of ``msg`` for the flood check: the interface's timestamp
        (arrival on the bus, so frames queued while an engine cycle was computed
        keep their spacing) with a wall clock, else ``now``."""
        if self._emulated or not msg.timestamp:
            return now
        return float(msg.timestamp)

    def _reject(self, reason: str, msg: can.Message | int, why: str) -> str:
        """Count one rejected frame under ``reason`` (mod 65536) and set its flag."""
        frame_id = msg if isinstance(msg, int) else msg.arbitration_id
        self.counters[reason] = (self.counters[reason] + 1) % 65536
        self.stats.rejected_total[reason] += 1
        self._flag({"crc": "CrcError", "counter": "CounterError"}.get(reason, "FrameRejected"))
        level = logging.WARNING if reason not in self._first_reject_logged else logging.DEBUG
        self._first_reject_logged.add(reason)
        log.log(level, "rejected frame 0x%03X (%s): %s", frame_id, reason, why)
        return reason

    def _flag(self, name: str) -> None:
        self._flag_time[name] = self.now()

    def _on_heartbeat(self, spec, values, now) -> None:
        self._hb_last = now
        self._hb_seen = True
        mismatch = int(values["HB_ProtocolVersion"]) != self.contract.protocol_version
        if mismatch and not self.protocol_mismatch:
            log.warning("bench speaks protocol version %d, this ECU %d",
                        int(values["HB_ProtocolVersion"]), self.contract.protocol_version)
        self.protocol_mismatch = mismatch
        if self.heartbeat_lost:
            log.info("bench heartbeat back")
        self.heartbeat_lost = False
        self._update_safe_state()
        return None

    def _on_op_point(self, spec, values, now) -> str | None:
        stopped = self._engine_stopped
        if spec.name == "BENCH_OpPointEngine":
            stopped = values["n_engine_rpm"] <= 0 or values["t_inj_us"] <= 0
            # stopped: the Ecu keeps its last running point (it has no "0 rpm")
            new = {} if stopped else {"n_engine_rpm": values["n_engine_rpm"],
                                      "t_inj_us": values["t_inj_us"]}
        else:
            new = {"u_supply_V": values["U_supply_V"], "p_gas_bar": values["p_gas_bar"],
                   "T_coil_degC": values["T_coil_degC"]}
        changed = {k: v for k, v in new.items() if self._op_applied.get(k) != v}
        if changed:
            try:
                self.ecu.set_operating_point(OperatingPointCommand(**changed))
            except ValueError as exc:
                # refused: does not refresh the timeout, last values kept
                return self._reject_semantic(spec, f"operating point refused: {exc}")
            self._op_applied.update(changed)
            log.info("operating point: %s", ", ".join(f"{k}={v:g}" for k, v in changed.items()))
        if stopped != self._engine_stopped:
            log.info("engine %s", "stopped by the bench" if stopped else "running")
            self._engine_stopped = stopped
        if not self._op_seen:
            # from now on both op-point frames are supervised
            self._op_seen = True
            for name in ("BENCH_OpPointEngine", "BENCH_OpPointEnv"):
                self._op_last.setdefault(self.contract.by_name[name].frame_id, now)
        self._op_last[spec.frame_id] = now
        return None

    def _reject_semantic(self, spec, why: str) -> str:
        """A frame that passed every contract check but the ECU refuses: out_of_range."""
        self.stats.frames_accepted -= 1
        return self._reject("out_of_range", spec.frame_id, why)

    def _on_command(self, spec: MessageSpec, values: Mapping[str, Any], now: float) -> None:
        self.stats.commands += 1
        seq = int(values["CMD_SeqNo"])
        action = CommandAction(int(values["CMD_Action"]))
        target = int(values["CMD_Target"])
        cylinder = None if target == 0 else target
        stop = CommandStop(int(values["CMD_Stop"]))
        mode = ControlMode(int(values["CMD_Mode"]))
        strategy = SearchStrategy(int(values["CMD_Strategy"]))
        if cylinder is not None and cylinder > self.n_cylinders:
            result = AckResult.REJECTED_INVALID
        else:
            result = self._execute(action, cylinder, stop, mode, strategy)
        self._manual_result = None
        log.info("command seq %d %s target %d stop %s mode %s strategy %s -> %s", seq,
                 action.label, target, stop.label, mode.label, strategy.label, result.label)
        self._ack(seq, result)

    def _execute(self, action: CommandAction, cylinder: int | None, stop: CommandStop,
                 mode: ControlMode, strategy: SearchStrategy) -> AckResult:
        """Run one command (cylinder already checked); its acknowledge result."""
        stop_name = None if stop is CommandStop.BOTH else stop.label
        if action is CommandAction.NONE:      # the fence of a manual pattern
            return self._manual_result if self._manual_result is not None else AckResult.ACCEPTED
        if action is CommandAction.CLEAR_FAULTS:
            self.counters = dict.fromkeys(REJECT_REASONS, 0)
            self._flag_time.clear()
            self._op_timeout = False
            return AckResult.ACCEPTED
        if action is CommandAction.SET_MODE and (cylinder is not None or stop_name is not None):
            return AckResult.REJECTED_INVALID   # a mode applies to every cylinder and stop
        if self.in_safe_state:
            return AckResult.REJECTED_STATE
        if action is CommandAction.REINIT:
            return self._call(self.ecu.request_reinit, cylinder, stop_name)
        if action is CommandAction.SET_STRATEGY:
            return self._set_strategy(strategy.label, cylinder, stop_name)
        result = self._call(self.ecu.set_mode, mode)
        if result is AckResult.ACCEPTED:
            self._mode = mode
        return result

    def _set_strategy(self, name: str, cylinder: int | None, stop: str | None) -> AckResult:
        """Switch now if the strategy's libraries are loaded and no earlier
        switch waits; else accept now and switch between two engine cycles once
        they are (:meth:`_switch_waiting_strategies`), in the order received.
        Why: scikit-learn (``bayes``) takes about 1 s to import, longer than a
        bench waits for an acknowledge, and the ECU would skip its cycles
        meanwhile. Everything the command names is already valid here."""
        if self._strategy_queue or not libraries_ready(name):
            self._strategy_queue.append((name, cylinder, stop))
            log.info("strategy %s: accepted, switching once its libraries are loaded", name)
            return AckResult.ACCEPTED
        return self._call(self.ecu.set_strategy, name, cylinder, stop)

    def _switch_waiting_strategies(self) -> None:
        """Apply waiting strategy switches whose libraries are now loaded, in order;
        none in the safe state (they were accepted before it: they are made once
        it ends, as a bench that lost its heartbeat for a moment expects)."""
        while (self._strategy_queue and not self.in_safe_state
               and libraries_ready(self._strategy_queue[0][0])):
            name, cylinder, stop = self._strategy_queue.popleft()
            try:
                self.ecu.set_strategy(name, cylinder, stop)
            except (ImportError, ValueError, RuntimeError) as exc:
                log.error("strategy %s for cylinder %s, stop %s not switched: %s",
                          name, cylinder or "all", stop or "both", exc)

    def _call(self, fn: Callable[..., Any], *args: Any) -> AckResult:
        try:
            fn(*args)
        except (ValueError, UnsafePatternError) as exc:
            log.warning("%s%r refused: %s", getattr(fn, "__name__", fn), args, exc)
            return AckResult.REJECTED_INVALID
        except RuntimeError as exc:
            log.warning("%s%r refused in this state: %s", getattr(fn, "__name__", fn), args, exc)
            return AckResult.REJECTED_STATE
        return AckResult.ACCEPTED

    def _ack(self, seq: int, result: AckResult) -> None:
        self._ack_seq, self._ack_result = seq, result
        self._ack_pending = True
        self._service_ack()

    def _on_manual_pattern(self, spec, values, now) -> str | None:
        target = int(values["MP_Target"])
        cylinder = None if target == 0 else target
        if cylinder is not None and cylinder > self.n_cylinders:
            self._manual_result = AckResult.REJECTED_INVALID
            return self._reject_semantic(spec, f"no cylinder {cylinder}")
        enable = int(values["MP_Enable"]) == 1
        if not enable:
            self._manual_result = self._call(self.ecu.set_manual_pattern, cylinder, None)
            if self._manual_result == AckResult.ACCEPTED:
                self._set_manual(cylinder, False)
            return None
        if self.in_safe_state:
            self._manual_result = AckResult.REJECTED_STATE
            log.warning("manual pattern refused in safe state")
            return None
        pattern = PulsePatternUs(values["MP_t_p_o_us"], values["MP_t_b_o_us"],
                                 values["MP_t_p_c_us"], values["MP_t_b_c_us"])
        try:
            self.ecu.set_manual_pattern(cylinder, pattern)
        except (UnsafePatternError, ValueError) as exc:
            self._manual_result = AckResult.REJECTED_INVALID
            return self._reject_semantic(spec, f"unsafe manual pattern {pattern}: {exc}")
        self._manual_result = AckResult.ACCEPTED
        self._set_manual(cylinder, True)
        log.info("manual pattern on %s: %s", "all" if cylinder is None else f"cyl{cylinder}", pattern)
        return None

    def _set_manual(self, cylinder: int | None, on: bool) -> None:
        for i in range(self.n_cylinders):
            if cylinder is None or cylinder == i + 1:
                self._manual[i] = on

    # ------------------------------------------------------------ supervision

    def _supervise(self) -> None:
        now = self.now()
        if not self.heartbeat_lost and now - self._hb_last > self._hb_spec.timeout_s:
            self.heartbeat_lost = True
            log.warning("%s (none for %.0f ms)", "bench heartbeat lost" if self._hb_seen else
                        "no bench heartbeat yet", self._hb_spec.timeout_s * 1e3)
        timeout = any(now - t > self.contract.by_id[fid].timeout_s for fid, t in self._op_last.items())
        if timeout and not self._op_timeout:
            log.warning("operating point timeout: last values kept")
        self._op_timeout = timeout
        self._update_safe_state()

    def _update_safe_state(self) -> None:
        want = self.heartbeat_lost or self.protocol_mismatch
        if want and not self.in_safe_state:
            reason = "heartbeat_lost" if self.heartbeat_lost else "protocol_mismatch"
            if any(self._manual):
                # the contract drops overrides on heartbeat loss (the Ecu would only
                # suspend them): the bench must set them again after it is back
                self._call(self.ecu.set_manual_pattern, None, None)
            self.ecu.enter_safe_state(reason)
            self.in_safe_state = True
            self._manual = [False] * self.n_cylinders
            self.stats.safe_state_entries += 1
            log.warning("safe state (%s): table values only, manual overrides dropped", reason)
        elif not want and self.in_safe_state:
            self.ecu.leave_safe_state()
            self.in_safe_state = False
            log.info("safe state left")

    # --------------------------------------------------------------- transmit

    def _next_tick_dt(self) -> float:
        return self.idle_tick_s if self._engine_stopped else float(self.ecu.cycle_period_s)

    def _tick(self) -> CycleReport | None:
        if self._engine_stopped:
            self._t_emu += self.idle_tick_s
            return None
        period = float(self.ecu.cycle_period_s)
        self._switch_waiting_strategies()
        report = self.ecu.step()
        self._t_emu += period
        self.stats.cycles += 1
        self._last_report = report
        manual = [bool(x) for x in report.status.manual_override]
        self._manual = (manual + [False] * self.n_cylinders)[: self.n_cylinders]
        self._mode = report.status.mode
        self._coil_by_cyl = {cr.cylinder: cr.coil_temp_est_C for cr in report.cylinders}
        for cr in report.cylinders:
            self._send_injection(report.cycle, cr)
        return report

    def _send_injection(self, cycle: int, cr) -> None:
        p = cr.pattern
        self._send("ECU_PulsePattern", {"Cylinder": cr.cylinder, "t_p_o_us": p.t_p_o_us,
                                        "t_b_o_us": p.t_b_o_us, "t_p_c_us": p.t_p_c_us,
                                        "t_b_c_us": p.t_b_c_us})
        self._send("ECU_Energy", {"Cylinder": cr.cylinder, "W_open": _energy(cr.w_open),
                                  "W_close": _energy(cr.w_close)})
        if self.send_true_energy:
            self._send("ECU_EnergyTrue", {"Cylinder": cr.cylinder,
                                          "W_open_true": _energy(cr.w_open_true),
                                          "W_close_true": _energy(cr.w_close_true)})
        self._send("ECU_OptimiserState", {
            "Cylinder": cr.cylinder, "EngineCycle": cycle % 65536,
            "Iter_open": min(int(cr.iter_open), 255), "Iter_close": min(int(cr.iter_close), 255),
            "OptState_open": int(cr.state_open), "OptState_close": int(cr.state_close),
            "ReinitReason_open": int(cr.reinit_reason_open),
            "ReinitReason_close": int(cr.reinit_reason_close)})

    def _service_tx(self, t_emu: float | None = None) -> None:
        """Send the acknowledge if pending, and every cyclic frame that is due.

        Due: ``GenMsgCycleTime`` after the previous one in emulated time
        (``t_emu``, default the end of the last tick), or in the bench-facing
        clock when the emulation runs slower than real time (a loaded host), so
        that the bench's receive timeouts hold either way. Never a burst.
        """
        self._service_ack()
        t = self._t_emu if t_emu is None else t_emu
        now = self.now()
        for spec in self._cyclic:
            due = self._next_due[spec.name]
            last = self._last_cyclic.get(spec.name)
            if t + 1e-9 >= due or (last is not None and now - last >= spec.cycle_s - 1e-9):
                self._send_cyclic(spec.name)
                self._last_cyclic[spec.name] = now
                nxt = due + spec.cycle_s
                self._next_due[spec.name] = nxt if nxt > t else t + spec.cycle_s

    def _service_ack(self) -> None:
        if not self._ack_pending:
            return
        now = self.now()
        spacing = self.contract.by_name["ECU_Status"].delay_s
        if self._last_event_status is not None and now - self._last_event_status < spacing - 1e-9:
            return
        self._ack_pending = False
        self._last_event_status = now
        self._send_cyclic("ECU_Status")

    def _send_cyclic(self, name: str) -> None:
        if name == "ECU_Status":
            self._send(name, self.status_values())
        elif name == "ECU_CoilTemp":
            values: dict[str, Any] = {"OptStrategy": self.ecu.strategy}
            for i, temp in self._coil_by_cyl.items():
                values[f"T_coil_est_cyl{i}_degC"] = temp
            self._send(name, values)
        elif name == "ECU_RejectCounters":
            page = self._rc_page
            self._rc_page ^= 1
            c = self.counters
            if page == 0:
                values = {"RC_Page": 0, "RC_Crc": c["crc"], "RC_Counter": c["counter"],
                          "RC_Length": c["length"]}
            else:
                values = {"RC_Page": 1, "RC_UnknownId": c["unknown_id"],
                          "RC_OutOfRange": c["out_of_range"], "RC_Flood": c["flood"]}
            self._send(name, values)

    def status_values(self) -> dict[str, float]:
        """The ECU_Status signal values as they would be sent now."""
        flags = self.flags()
        mode = StatusMode.MIXED if any(self._manual) else StatusMode(int(self._mode))
        values: dict[str, float] = {
            "ST_EcuState": self.ecu_state, "ST_CmdAckSeqNo": self._ack_seq,
            "ST_CmdAckResult": self._ack_result, "ST_Mode": mode,
        }
        for name in _FLAG_NAMES:
            values["ST_F_" + name] = int(flags[name])
        if self._last_report is not None:
            values["U_supply_meas_V"] = self._last_report.status.u_supply_meas_V
            values["p_gas_meas_bar"] = self._last_report.status.p_gas_meas_bar
        return values

    def _send(self, name: str, values: Mapping[str, float]) -> None:
        spec = self.contract.by_name[name]
        counter = self._tx_counter[spec.frame_id]
        data = self.contract.encode(name, values, counter)
        msg = can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:   # e.g. ENOBUFS on socketcan
            self.stats.tx_errors += 1
            if self.stats.tx_errors == 1 or self.stats.tx_errors % 1000 == 0:
                log.error("send of %s failed (%d so far): %s", name, self.stats.tx_errors, exc)
            return
        self._tx_counter[spec.frame_id] = (counter + 1) % 15
        self.stats.frames_tx += 1


def _check_strategy_table() -> None:
    """The contract's ``CMD_Strategy`` table must be the strategy registry, in
    its order (one list: the raw value of a name is its place there)."""
    labels = [m.label for m in SearchStrategy]
    if labels != list(STRATEGIES):
        raise ContractError(f"CMD_Strategy values {labels} are not the ECU's strategies "
                            f"{list(STRATEGIES)} (controller.strategies.STRATEGIES)")


def _energy(w: float) -> float:
    """Energy for the wire: NaN/inf/above 1 -> 1 (saturated), below 0 -> 0."""
    w = float(w)
    if math.isnan(w) or w > 1.0:
        return 1.0
    return max(w, 0.0)

