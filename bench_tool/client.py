"""Typed bench client of the CAN contract ``dbc/cng_injector.dbc``.

It knows the DBC (through :mod:`cng_contract`, the codec, E2E and receive
rules both sides share) and python-can only, nothing from ``ecu_emulator``, so
the same code drives the emulator on a virtual/remote bus and a real ECU on
SocketCAN::

    import can
    from bench_tool.client import BenchClient

    with can.Bus(interface="remote", channel="ws://127.0.0.1:54701/") as bus, \\
            BenchClient(bus) as bench:
        bench.set_operating_point(n_engine_rpm=6000, t_inj_us=3000, u_supply_V=14,
                                  p_gas_bar=8, T_coil_degC=20)
        bench.wait_for(lambda: (r := bench.latest(1)) and r.state_open == "converged", 10)
        for cycle in bench.cycle_reports():
            print(cycle.engine_cycle, [c.w_open for c in cycle.cylinders])

What it does on the bus (dbc/README.md):

- E2E Profile 1A on every frame it sends, one alive counter per id; every
  received frame is checked (:class:`cng_contract.Receiver`: id, length, CRC,
  alive counter, range, value tables) and bad ones are counted by reason in
  :attr:`BenchClient.rx_errors`. The contract's policy for the bench
  (:data:`cng_contract.BENCH_POLICY`): a value outside the DBC range raises
  ``ValueError`` and nothing is sent; enumerations are read as their labels.
- A background thread sends ``BENCH_Heartbeat`` every ``GenMsgCycleTime``
  and, once :meth:`BenchClient.set_operating_point` was called, the two
  operating-point frames with it. It is our own thread rather than python-can's
  ``send_periodic(..., modifier_callback=...)``: that callback exists in
  python-can 4.6 but ``python-can-remote``'s ``RemoteBus`` silently ignores it
  (the server would repeat one frame with a frozen E2E counter), and the
  thread-based task catches up after a stall with a burst, which the ECU
  counts as a flood. This thread never sends two frames of one id closer than
  half their cycle time.
- One bench at a time keeps the ECU alive. Two benches beating at once
  interleave their alive counters, and the ECU's counter check rejects about
  half of each one's heartbeats (every valid frame resynchronises it), so a
  stall of either can reach the 500 ms heartbeat time-out. The client tells
  another bench's ``BENCH_Heartbeat`` from the echo of its own (by the frame's
  bytes, which carry our counter and bench time) and counts them in
  :attr:`BenchClient.foreign_heartbeats`. With ``yield_heartbeat=True`` (the
  CLI's one-shot commands) it listens 250-400 ms before its first beat and
  sends none while another bench beats; it takes over after 250-400 ms of
  silence of the other (a stalled or closed dashboard) and falls silent again
  when the other beats again (the silence drawn at random each time, so that
  two yielding clients settle on one); its first command waits for the first
  decision. A long-running client keeps beating and says in :attr:`BenchClient.link_note`
  (the dashboard's link line) and once in the log that another bench beats.
- Commands (``BENCH_Command``) carry a new ``CMD_SeqNo`` and return when
  ``ECU_Status`` echoes it (``ST_CmdAckSeqNo``/``ST_CmdAckResult``); they are
  retried with the same ``SeqNo`` every ``ack_timeout_s`` and give up after
  ``response_timeout_s`` (default from the DBC: three ``ECU_Status``
  timeouts, 1.5 s) with :class:`NoEcuResponse`. A result
  other than ``accepted`` raises :class:`CommandRejected`. Frames of one id are
  spaced by at least ``GenMsgDelayTime`` plus a margin, so the ECU's flood
  check never fires on the bench's own requests.
- ``BENCH_ManualPattern`` has no sequence number: the client sends it followed
  by a ``BENCH_Command`` with ``CMD_Action = none`` (a fence), which the ECU
  acknowledges with the pattern's result (``rejected_invalid`` if it lies
  outside the ECU's safe limits). See ``ecu_emulator/can_node.py``.
- Per-injection frames are grouped per cylinder (a group opens on
  ``ECU_PulsePattern`` and closes on ``ECU_OptimiserState``, which carries
  ``EngineCycle``) and groups into engine cycles.

Thread-safety: all state is behind one lock; the receive side runs in a
python-can :class:`can.Notifier` thread; public methods may be called from any
thread. One command at a time (others wait).
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, TypeVar

import can

from cng_contract import (
    BENCH_POLICY,
    DBC_ENV_VAR,
    DBC_FILE_NAME,
    REJECT_SIGNALS,
    CommandAction,
    Contract,
    ControlMode,
    MessageSpec,
    Receiver,
    SearchStrategy,
    find_dbc,
)

__all__ = ["DBC_ENV_VAR", "DBC_FILE_NAME", "Ack", "BenchClient", "BenchError", "CommandRejected",
           "CycleReport", "CycleStream", "EcuStatus", "InjectionReport", "NoEcuResponse",
           "PulsePattern", "WaitTimeout", "find_dbc"]

log = logging.getLogger(__name__)

T = TypeVar("T")

_FLAG_PREFIX = "ST_F_"
#: Silence of the ECU [s] after which the bench takes it for a restart (or a
#: reconnection) and forgets its alive counters: the first valid frame after
#: a gap is accepted (dbc/README.md). Longer than any cycle time of the DBC.
ECU_GAP_S = 1.0
#: Range of the silence, in heartbeat cycles, after which a yielding client
#: beats itself: at start-up (it listens first) and when the other bench
#: stops (2.5-4 x 100 ms: the ECU's heartbeat time-out is 500 ms).
YIELD_TAKEOVER_CYCLES = (2.5, 4.0)
#: How long [s] the dashboard's link line says that another bench beats
#: after its last heartbeat was seen.
OTHER_BENCH_NOTE_S = 10.0
_TARGETS = {None: "all", 1: "cyl1", 2: "cyl2", 3: "cyl3", 4: "cyl4"}
_STOPS = {None: "both", "both": "both", "opening": "opening", "closing": "closing"}


# ----------------------------------------------------------------------------- errors

class BenchError(Exception):
    """Base class of the client's errors."""


class NoEcuResponse(BenchError, TimeoutError):
    """The ECU did not answer (no status, no acknowledge, no reports) in time."""


class CommandRejected(BenchError):
    """The ECU acknowledged a request with a result other than ``accepted``."""

    def __init__(self, what: str, seq_no: int, result: str, detail: str = ""):
        self.what, self.seq_no, self.result = what, seq_no, result
        super().__init__(f"{what} rejected by the ECU: {result} (seq {seq_no})"
                         + (f"; {detail}" if detail else ""))


class WaitTimeout(BenchError, TimeoutError):
    """:meth:`BenchClient.wait_for` ran out of time while the ECU was talking."""


# ------------------------------------------------------------------------ data types

@dataclass(frozen=True)
class PulsePattern:
    """Brake-pulse pattern in µs (positions from pulse start / pulse end, widths)."""

    t_p_o_us: float
    t_b_o_us: float
    t_p_c_us: float
    t_b_c_us: float


@dataclass(frozen=True)
class InjectionReport:
    """One cylinder's per-injection report (the four frames of one group).

    Fields of a frame that did not arrive are ``None`` (``complete`` is then
    False); ``w_*_true`` are ``None`` for a real ECU (no ``ECU_EnergyTrue``).
    Energies are dimensionless (0 = no bouncing); states and reasons are the
    DBC value-table labels.
    """

    cylinder: int
    engine_cycle: int
    pattern: PulsePattern | None
    w_open: float | None
    w_close: float | None
    w_open_true: float | None
    w_close_true: float | None
    iter_open: int
    iter_close: int
    state_open: str
    state_close: str
    reinit_reason_open: str
    reinit_reason_close: str
    complete: bool
    rx_time: float            #: client monotonic time of the closing frame [s]


@dataclass(frozen=True)
class CycleReport:
    """All cylinders' reports of one engine cycle, in arrival (= firing) order."""

    engine_cycle: int
    cylinders: tuple[InjectionReport, ...]

    def cylinder(self, n: int) -> InjectionReport | None:
        """The report of cylinder ``n`` (1-based) in this cycle, if it arrived."""
        return next((c for c in self.cylinders if c.cylinder == n), None)


@dataclass(frozen=True)
class EcuStatus:
    """The latest ``ECU_Status``, ``ECU_CoilTemp`` and ``ECU_RejectCounters``."""

    state: str                                #: init / running / degraded / safe_state
    mode: str                                 #: command mode, or "mixed"
    ack_seq_no: int
    ack_result: str
    flags: Mapping[str, bool]                 #: ST_F_* without the prefix, e.g. "HeartbeatLost"
    u_supply_meas_V: float
    p_gas_meas_bar: float
    coil_temps_degC: tuple[float | None, ...]  #: per cylinder 1..4, None before the first
    #: search strategy of all optimisers, or "mixed" (``ECU_CoilTemp.OptStrategy``);
    #: None before the first ``ECU_CoilTemp``
    strategy: str | None
    reject_counters: Mapping[str, int]        #: crc, counter, length, unknown_id, out_of_range, flood
    rx_time: float                            #: client monotonic time of the ECU_Status [s]

    @property
    def active_flags(self) -> frozenset[str]:
        """Names of the flags that are set."""
        return frozenset(k for k, v in self.flags.items() if v)


@dataclass(frozen=True)
class Ack:
    """An accepted request."""

    seq_no: int
    result: str
    attempts: int
    latency_s: float


class _Listener(can.Listener):
    def __init__(self, client: "BenchClient"):
        self._client = client

    def on_message_received(self, msg: can.Message) -> None:
        self._client._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._client._on_bus_error(exc)


# ----------------------------------------------------------------------------- client

class CycleStream:
    """Iterator over the engine cycles one :class:`BenchClient` receives, from
    its creation on (see :meth:`BenchClient.cycle_reports`)."""

    def __init__(self, client: BenchClient, q: queue.Queue, timeout_s: float):
        self._client = client
        self._queue = q
        self._timeout_s = timeout_s
        self._closed = False

    def __iter__(self) -> CycleStream:
        return self

    def __next__(self) -> CycleReport:
        if self._closed:
            raise StopIteration
        try:
            item = self._queue.get(timeout=self._timeout_s)
        except queue.Empty:
            raise NoEcuResponse(self._client._silence_message("cycle reports")) from None
        if isinstance(item, Exception):
            raise NoEcuResponse(f"bus failed: {item}") from item
        return item

    def close(self) -> None:
        """Stop buffering; iterating afterwards ends at once."""
        if not self._closed:
            self._closed = True
            self._client._unsubscribe(self._queue)

    def __enter__(self) -> CycleStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:   # a stream left behind must not buffer forever
        self.close()


class BenchClient:
    """The bench side of the CAN contract on one python-can bus (which the caller owns).

    :param bus: an open python-can bus (virtual, remote, socketcan, ...).
    :param dbc_path: explicit DBC path, else :func:`find_dbc`.
    :param heartbeat: start the heartbeat thread at once (see :meth:`start_heartbeat`).
    :param yield_heartbeat: send no heartbeat while another bench's is on the
        bus (for a short command beside a running dashboard; see the module
        docstring). The operating-point frames are sent either way.
    :param takeover_s: with ``yield_heartbeat``, the other bench's silence
        after which this one beats; default drawn from 250-400 ms each time.
    :param response_timeout_s: how long a request waits for the ECU before
        :class:`NoEcuResponse` (also: no frame at all for this long while waiting);
        default three ``ECU_Status`` ``GenMsgTimeoutTime`` of the DBC (1.5 s).
    :param ack_timeout_s: time between retries of an unacknowledged command;
        default three ``ECU_Status`` ``GenMsgCycleTime`` (0.3 s).
    :param report_queue: maximum engine cycles buffered per :meth:`cycle_reports`
        iterator (the oldest are dropped and counted when a consumer is slow).
    """

    def __init__(self, bus: can.BusABC, dbc_path: str | os.PathLike[str] | None = None, *,
                 heartbeat: bool = True, yield_heartbeat: bool = False,
                 takeover_s: float | None = None, response_timeout_s: float | None = None,
                 ack_timeout_s: float | None = None, report_queue: int = 10_000):
        self.bus = bus
        self.yield_heartbeat = yield_heartbeat
        self.takeover_s = takeover_s
        self._rng = random.Random()
        self.contract = Contract(dbc_path, policy=BENCH_POLICY)
        status = self.contract.by_name["ECU_Status"]
        # Defaults from the DBC: a request may take three status timeouts, and
        # a retry waits three status cycles for its acknowledge (a lost frame
        # or two, and the ECU's spacing of event statuses, fit in).
        self.response_timeout_s = (3.0 * status.timeout_s if response_timeout_s is None
                                   else response_timeout_s)
        self.ack_timeout_s = 3.0 * status.cycle_s if ack_timeout_s is None else ack_timeout_s
        self._report_queue = report_queue
        self._clock = time.monotonic
        self._t0 = self._clock()

        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._cmd_lock = threading.Lock()

        c = self.contract
        self._tx_counter = {s.frame_id: 0 for s in c.by_id.values() if s.sender == "BENCH"}
        self._last_sent: dict[int, float] = {}
        # (id, bytes) of our last frames: an interface that echoes our own
        # frames (udp_multicast does) must not make us see a second bench.
        self._sent_recent: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=64)
        self._echo_lock = threading.Lock()
        self._heartbeat_id = c.by_name["BENCH_Heartbeat"].frame_id
        #: BENCH_Heartbeat frames of another bench seen on the bus
        self.foreign_heartbeats = 0
        self._foreign_hb_at: float | None = None
        self._foreign_hb_logged = False
        self._receiver = Receiver(c, "ECU")
        self.rx_errors: dict[str, int] = dict.fromkeys(
            ("unknown_id", "length", "crc", "counter", "out_of_range"), 0)
        self.frames_rx = 0
        self.frames_tx = 0
        self.dropped_cycles = 0
        self.incomplete_groups = 0
        self._bus_error: Exception | None = None
        self._last_ecu_frame: float | None = None
        #: (time.monotonic(), text) of each resynchronisation (ECU gap, reconnection)
        self.link_events: list[tuple[float, str]] = []

        self._status: dict[str, Any] | None = None
        self._status_time = 0.0
        self._status_gen = 0
        self._coil: dict[int, float] = {}
        self._strategy: str | None = None
        self._rejects: dict[str, int] = {}
        self._partial: dict[int, dict[str, Any]] = {}
        self._latest: dict[int, InjectionReport] = {}
        self._cur_cycle: int | None = None
        self._cur_groups: list[InjectionReport] = []
        self._cylinders_per_cycle = 0
        self._cur_clean = False
        self._seen_cycle_end = False
        self._subscribers: list[queue.Queue] = []
        self._seq = 0

        self._op_values: dict[str, dict[str, float]] | None = None
        self._hb_stop = threading.Event()
        # set once the heartbeat thread beat (or yielded to another bench) for
        # the first time: a command sent before it would find an ECU nobody keeps
        # alive in its safe state, and be refused
        self._hb_decided = threading.Event()
        self._hb_thread: threading.Thread | None = None

        self._notifier = can.Notifier(bus, [_Listener(self)], timeout=0.1)
        if heartbeat:
            self.start_heartbeat()

    # ------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Stop the heartbeat and the receive thread (the bus stays open)."""
        self.stop_heartbeat()
        self._notifier.stop(timeout=1.0)
        with self._cond:
            self._cond.notify_all()

    def add_listener(self, listener: can.Listener) -> None:
        """Also hand every received frame to ``listener`` (e.g. a ``can.Logger``),
        from the client's receive thread; the bus can have only one reader."""
        self._notifier.add_listener(listener)

    def remove_listener(self, listener: can.Listener) -> None:
        """Stop handing frames to ``listener`` (it is not stopped)."""
        self._notifier.remove_listener(listener)

    def __enter__(self) -> "BenchClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start_heartbeat(self) -> None:
        """Start sending BENCH_Heartbeat (and the operating point, once set) cyclically."""
        if self._hb_thread is not None and self._hb_thread.is_alive():
            return
        self._hb_stop.clear()
        self._hb_decided.clear()
        self._hb_thread = threading.Thread(target=self._cyclic_loop, name="bench-heartbeat",
                                           daemon=True)
        self._hb_thread.start()

    def stop_heartbeat(self) -> None:
        """Stop the cyclic frames (the ECU falls back to its safe state after 500 ms)."""
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
            self._hb_thread = None

    # ------------------------------------------------------------- requests

    def set_operating_point(self, *, n_engine_rpm: float | None = None,
                            t_inj_us: float | None = None, u_supply_V: float | None = None,
                            p_gas_bar: float | None = None,
                            T_coil_degC: float | None = None) -> None:
        """Set the operating point the bench imposes (rpm, µs, V, bar, °C).

        The first call must give ``n_engine_rpm`` and ``t_inj_us`` (0 = engine
        stopped); values not given keep their previous value, the environment
        initially the DBC initial values (14 V, 8 bar, 20 °C). Both
        operating-point frames are sent at once and then cyclically with the
        heartbeat. The contract has no acknowledge for them: this returns once
        an ``ECU_Status`` received afterwards shows the ECU out of ``init``.
        Raises ``ValueError`` for values outside the DBC range (nothing is sent
        then), :class:`NoEcuResponse` if no status comes, :class:`CommandRejected`
        if the ECU stays in ``init``.
        """
        c = self.contract
        with self._lock:
            current = self._op_values
        if current is None:
            if n_engine_rpm is None or t_inj_us is None:
                raise ValueError("the first operating point needs n_engine_rpm and t_inj_us "
                                 "(0 = engine stopped)")
            current = {name: c.initial_values(name)
                       for name in ("BENCH_OpPointEngine", "BENCH_OpPointEnv")}
        new = {k: dict(v) for k, v in current.items()}
        given = {"BENCH_OpPointEngine": {"n_engine_rpm": n_engine_rpm, "t_inj_us": t_inj_us},
                 "BENCH_OpPointEnv": {"U_supply_V": u_supply_V, "p_gas_bar": p_gas_bar,
                                      "T_coil_degC": T_coil_degC}}
        for name, values in given.items():
            for key, value in values.items():
                if value is not None:
                    new[name][key] = float(value)
            c.encode(name, new[name], 0)   # validates the range (ValueError)
        with self._lock:
            self._op_values = new
            gen = self._status_gen
        self._require_bus()
        for name in ("BENCH_OpPointEngine", "BENCH_OpPointEnv"):
            self._send_spaced(name, new[name])
        deadline = self._clock() + self.response_timeout_s
        with self._cond:
            while True:
                st = self._status
                if self._status_gen > gen and st is not None and st["ST_EcuState"] != "init":
                    return
                remaining = deadline - self._clock()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining, 0.05))
            if self._status_gen == gen:
                raise NoEcuResponse(self._silence_message("the operating point"))
        raise CommandRejected("operating point", 0, "ignored",
                              "the ECU is still in init (values refused? see reject counters)")

    def request_reinit(self, cylinder: int | None = None, stop: str | None = None) -> Ack:
        """Restart the optimiser(s) from the look-up table (cylinder 1..4 or all;
        stop "opening", "closing" or both)."""
        return self._command("reinit", "reinit", target=_target(cylinder), stop=_stop(stop))

    def set_mode(self, mode: str) -> Ack:
        """Switch all cylinders to ``mode``: "closed_loop_2d", "closed_loop_1d",
        "table_only" or "off"."""
        ControlMode.from_label(mode)    # ValueError naming the modes
        return self._command(f"set_mode {mode}", CommandAction.SET_MODE.label, mode=mode)

    def set_strategy(self, name: str, cylinder: int | None = None,
                     stop: str | None = None) -> Ack:
        """Switch the search strategy of ``cylinder`` (1..4 or all) and ``stop``
        ("opening", "closing" or both) to ``name`` ("dfp", "bayes",
        "nelder_mead" or "spsa"): the ECU starts fresh optimisers of that kind
        from its table. The active one is :attr:`EcuStatus.strategy`."""
        SearchStrategy.from_label(name)    # ValueError naming the strategies
        return self._command(f"set_strategy {name}", CommandAction.SET_STRATEGY.label,
                             target=_target(cylinder), stop=_stop(stop), strategy=name)

    def clear_faults(self) -> Ack:
        """Reset the ECU's latched fault flags and reject counters."""
        return self._command("clear_faults", "clear_faults")

    def ping(self) -> Ack:
        """A no-op command (CMD_Action none): proves the ECU acknowledges."""
        return self._command("ping", "none")

    def set_manual_pattern(self, cylinder: int | None, t_p_o_us: float, t_b_o_us: float,
                           t_p_c_us: float, t_b_c_us: float) -> Ack:
        """Override the pulse pattern of ``cylinder`` (1..4, or None = all) open loop.

        Raises ``ValueError`` outside the DBC field ranges and
        :class:`CommandRejected` (``rejected_invalid``) when the ECU finds the
        pattern outside its safe limits (it is then not applied).
        """
        values = {"MP_Target": _target(cylinder), "MP_Enable": "on", "MP_t_p_o_us": t_p_o_us,
                  "MP_t_b_o_us": t_b_o_us, "MP_t_p_c_us": t_p_c_us, "MP_t_b_c_us": t_b_c_us}
        self.contract.encode("BENCH_ManualPattern", values, 0)
        return self._command(f"manual pattern {values}", "none",
                             pre_send=lambda: self._send_spaced("BENCH_ManualPattern", values))

    def clear_manual_pattern(self, cylinder: int | None = None) -> Ack:
        """End the manual override of ``cylinder`` (or all): back to the commanded mode."""
        values = {"MP_Target": _target(cylinder), "MP_Enable": "off", "MP_t_p_o_us": 0,
                  "MP_t_b_o_us": 0, "MP_t_p_c_us": 0, "MP_t_b_c_us": 0}
        return self._command("clear manual pattern", "none",
                             pre_send=lambda: self._send_spaced("BENCH_ManualPattern", values))

    # ---------------------------------------------------------------- views

    def latest(self, cylinder: int) -> InjectionReport | None:
        """The latest complete-or-not report of ``cylinder`` (1-based), None before any."""
        with self._lock:
            return self._latest.get(cylinder)

    def status(self) -> EcuStatus:
        """The latest ECU status; waits for a fresh one if the last is older than
        ``response_timeout_s`` (then :class:`NoEcuResponse`)."""
        deadline = self._clock() + self.response_timeout_s
        with self._cond:
            while self._status is None or self._clock() - self._status_time > self.response_timeout_s:
                remaining = deadline - self._clock()
                if remaining <= 0 or self._bus_error is not None:
                    raise NoEcuResponse(self._silence_message("status"))
                self._cond.wait(min(remaining, 0.05))
            return self._make_status()

    def wait_for(self, predicate: Callable[[], T], timeout_s: float) -> T:
        """Wait until ``predicate()`` is truthy and return its value.

        Re-evaluated after every received frame. Raises :class:`WaitTimeout`
        after ``timeout_s``, or :class:`NoEcuResponse` as soon as the ECU has
        been silent for ``response_timeout_s``.
        """
        deadline = self._clock() + timeout_s
        start = self._clock()
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                now = self._clock()
                last = self._last_ecu_frame if self._last_ecu_frame is not None else start
                if self._bus_error is not None or now - max(last, start) > self.response_timeout_s:
                    raise NoEcuResponse(self._silence_message("wait_for"))
                if now >= deadline:
                    raise WaitTimeout(f"condition not met within {timeout_s:g} s")
                self._cond.wait(min(deadline - now, 0.05))

    def next_cycles(self, n: int = 1, timeout_s: float | None = None) -> list[CycleReport]:
        """Block until ``n`` engine cycles have completed after this call; return them.

        Unlike keeping one :meth:`cycle_reports` iterator (which buffers every
        cycle since it was created), this never returns cycles from before the
        call, e.g. from before a command was acknowledged. ``timeout_s`` is per
        cycle (default ``response_timeout_s``): :class:`NoEcuResponse`.
        """
        out: list[CycleReport] = []
        if n <= 0:
            return out
        with self._lock:
            in_progress = self._cur_cycle if self._cur_groups else None
        with self.cycle_reports(timeout_s=timeout_s) as stream:
            for cycle in stream:
                if in_progress is not None and cycle.engine_cycle == in_progress:
                    continue    # partly received before the call: computed before it
                in_progress = None
                out.append(cycle)
                if len(out) >= n:
                    break
        return out

    def cycle_reports(self, timeout_s: float | None = None) -> CycleStream:
        """Engine cycles as they arrive, buffered from this call on.

        Cycles are kept while the caller does not iterate (up to
        ``report_queue``, oldest dropped first), so a stream opened before an
        event sees every cycle after it; a long-lived stream returns old cycles,
        so use :meth:`next_cycles` to wait for cycles after an event. Iterating
        raises :class:`NoEcuResponse` when no cycle arrives within ``timeout_s``
        (default ``response_timeout_s``; pass more at very low engine speed).
        Close the stream (or use it as a context manager) when done with it.
        """
        q: queue.Queue = queue.Queue(maxsize=self._report_queue)
        with self._lock:
            self._subscribers.append(q)
        wait = self.response_timeout_s if timeout_s is None else timeout_s
        return CycleStream(self, q, wait)

    def _unsubscribe(self, q: queue.Queue) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    # ------------------------------------------------------------- commands

    def _next_seq(self) -> int:
        shown = self._status["ST_CmdAckSeqNo"] if self._status else None
        seq = self._seq
        while True:
            seq = seq % 255 + 1      # 1..255; 0 is the ECU's "no command yet"
            if seq != shown:
                break
        self._seq = seq
        return seq

    def _command(self, what: str, action: str, *, target: str = "all", stop: str = "both",
                 mode: str = "off", strategy: str = "dfp",
                 pre_send: Callable[[], None] | None = None) -> Ack:
        with self._cmd_lock:
            start = self._clock()
            deadline = start + self.response_timeout_s
            self._require_bus()
            if self._hb_thread is not None:
                self._hb_decided.wait(max(0.0, deadline - self._clock()))
            with self._cond:
                while self._status is None:   # need one status: alive, and its SeqNo
                    remaining = deadline - self._clock()
                    if remaining <= 0 or self._bus_error is not None:
                        raise NoEcuResponse(self._silence_message(what))
                    self._cond.wait(min(remaining, 0.05))
                seq = self._next_seq()
            values = {"CMD_Action": action, "CMD_SeqNo": seq, "CMD_Target": target,
                      "CMD_Stop": stop, "CMD_Mode": mode, "CMD_Strategy": strategy}
            attempts = 0
            while True:
                attempts += 1
                if pre_send is not None:
                    pre_send()
                with self._lock:
                    gen = self._status_gen
                self._send_spaced("BENCH_Command", values)
                retry_at = min(self._clock() + self.ack_timeout_s, deadline)
                with self._cond:
                    while True:
                        st = self._status
                        if self._status_gen > gen and st["ST_CmdAckSeqNo"] == seq \
                                and st["ST_CmdAckResult"] != "none":
                            result = st["ST_CmdAckResult"]
                            if result != "accepted":
                                detail = {"rejected_invalid": "value or combination not allowed"
                                          " (for a manual pattern: outside the safe limits)",
                                          "rejected_state": "not allowed in ECU state "
                                          + str(st["ST_EcuState"])}.get(result, "")
                                raise CommandRejected(what, seq, result, detail)
                            return Ack(seq, result, attempts, self._clock() - start)
                        remaining = retry_at - self._clock()
                        if remaining <= 0 or self._bus_error is not None:
                            break
                        self._cond.wait(min(remaining, 0.05))
                if self._clock() >= deadline or self._bus_error is not None:
                    raise NoEcuResponse(f"no acknowledge of {what} (seq {seq}) within "
                                        f"{self.response_timeout_s:g} s, {attempts} attempt(s); "
                                        + self._silence_message(what))
                log.debug("no acknowledge of seq %d yet, retrying", seq)

    # --------------------------------------------------------------- sending

    def _min_spacing(self, spec: MessageSpec) -> float:
        """Our spacing per id: the ECU's flood limit plus margin for its receive jitter."""
        if spec.send_type == "Event":
            return spec.delay_s * 1.2 + 0.005
        return spec.cycle_s / 2.0

    def _send_spaced(self, name: str, values: Mapping[str, Any]) -> None:
        spec = self.contract.by_name[name]
        with self._send_lock:
            last = self._last_sent.get(spec.frame_id)
            if last is not None:
                wait = last + self._min_spacing(spec) - self._clock()
                if wait > 0:
                    time.sleep(wait)
            counter = self._tx_counter[spec.frame_id]
            data = self.contract.encode(name, values, counter)
            msg = can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)
            with self._echo_lock:
                self._sent_recent.append((spec.frame_id, bytes(data)))
            try:
                self.bus.send(msg)
            except (can.CanError, OSError) as exc:   # OSError: a remote peer gone
                raise NoEcuResponse(f"cannot send {name}: {type(exc).__name__}: {exc}") from exc
            self._tx_counter[spec.frame_id] = (counter + 1) % 15
            self._last_sent[spec.frame_id] = self._clock()
            self.frames_tx += 1

    def _cyclic_loop(self) -> None:
        hb = self.contract.by_name["BENCH_Heartbeat"]
        period = hb.cycle_s
        # A yielding client listens first, takes over after a silence of the
        # other bench (well inside the ECU's 500 ms time-out; a stalled dashboard
        # must not leave the ECU unattended) and falls silent again when that
        # bench beats again. The silence it waits for is drawn at random each
        # time, so two yielding clients do not keep taking over together.
        takeover_s = self._draw_takeover_s(period)
        started = next_t = self._clock()
        beating = not self.yield_heartbeat
        while not self._hb_stop.wait(max(0.0, next_t - self._clock())):
            try:
                if self.yield_heartbeat:
                    if beating and self._other_bench_beating(1.5 * period):
                        beating, takeover_s = False, self._draw_takeover_s(period)
                    elif not beating and not self._other_bench_beating(takeover_s, since=started):
                        beating = True
                if beating:
                    self._send_spaced("BENCH_Heartbeat", {
                        "HB_ProtocolVersion": self.contract.protocol_version,
                        "HB_BenchTime_s": (self._clock() - self._t0) % 4294967.0})
                with self._lock:
                    op = self._op_values
                if op is not None:
                    for name, values in op.items():
                        if self._clock() - self._last_sent.get(self.contract.by_name[name].frame_id,
                                                               -1e9) >= period * 0.75:
                            self._send_spaced(name, values)
            except Exception as exc:  # keep beating; a dead bus shows in the waits
                log.warning("cyclic send failed: %s", exc)
                if self._hb_stop.wait(0.5):
                    break
            if beating or self.foreign_heartbeats:   # we beat, or another bench does
                self._hb_decided.set()
            now = self._clock()
            # silent, it looks again soon: the take-over must not wait a whole cycle
            next_t = max(next_t + period, now + period / 2) if beating else now + period / 5

    def _draw_takeover_s(self, period: float) -> float:
        if self.takeover_s is not None:
            return self.takeover_s
        return self._rng.uniform(*YIELD_TAKEOVER_CYCLES) * period

    def _other_bench_beating(self, within_s: float, since: float | None = None) -> bool:
        """Whether another bench's BENCH_Heartbeat arrived within ``within_s``;
        with ``since`` (a time of our clock), a silence counts only from then."""
        with self._lock:
            at = self._foreign_hb_at
        if since is not None:
            at = since if at is None else max(at, since)
        return at is not None and self._clock() - at < within_s

    def _require_bus(self) -> None:
        if self._bus_error is not None:
            raise NoEcuResponse(f"bus failed: {self._bus_error}")

    # ------------------------------------------------------------- receiving

    def _on_bus_error(self, exc: Exception) -> None:
        log.error("bus receive failed: %s", exc)
        with self._cond:
            self._bus_error = exc
            for q in self._subscribers:
                _put_drop_oldest(q, exc)
            self._cond.notify_all()

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        now = self._clock()
        spec = self.contract.by_id.get(msg.arbitration_id)
        with self._cond:
            self.frames_rx += 1
            if spec is not None and spec.sender != "ECU":
                if spec.frame_id == self._heartbeat_id and not self._own_echo(msg):
                    self._note_other_bench(now)
                return   # another bench's frame (or our own echo): not for us
            if self._last_ecu_frame is not None and now - self._last_ecu_frame > ECU_GAP_S:
                self._resync_locked(f"ECU silent for {now - self._last_ecu_frame:.1f} s")
            verdict = self._receiver.check(msg, now)
            if verdict.reason is not None:
                self.rx_errors[verdict.reason] += 1
                return
            assert verdict.spec is not None and verdict.values is not None
            self._last_ecu_frame = now
            self._apply(verdict.spec.name, verdict.values, now)
            self._cond.notify_all()

    def _own_echo(self, msg: can.Message) -> bool:
        with self._echo_lock:
            return (msg.arbitration_id, bytes(msg.data)) in self._sent_recent

    def _note_other_bench(self, now: float) -> None:
        self.foreign_heartbeats += 1
        self._foreign_hb_at = now
        if not self._foreign_hb_logged:
            self._foreign_hb_logged = True
            if self.yield_heartbeat:
                log.info("another bench keeps the ECU alive: this client sends no heartbeat "
                         "while that one beats")
            else:
                log.warning("another bench sends BENCH_Heartbeat on this bus: interleaved, the "
                            "ECU's counter check rejects about half of each bench's heartbeats "
                            "(one-shot bench-tool commands stay quiet; a second dashboard or "
                            "script does not)")

    # ------------------------------------------------- restarts and reconnections

    def resync(self, why: str) -> None:
        """Forget the ECU's alive counters (after a reconnection of the bus, see
        ``bench_tool.reconnect``): the next valid frame of each id is accepted."""
        with self._cond:
            self._resync_locked(why)

    def _resync_locked(self, why: str) -> None:
        self._receiver.reset()
        self._last_ecu_frame = None
        self.link_events.append((self._clock(), why))
        del self.link_events[:-100]
        log.warning("E2E counters resynchronised: %s", why)

    @property
    def link_note(self) -> str | None:
        """One line for the dashboard about the last resynchronisation and about
        another bench beating on the bus (None if neither)."""
        now = self._clock()
        parts = []
        with self._lock:
            if self.link_events:
                t, why = self.link_events[-1]
                parts.append(f"resynchronised {len(self.link_events)}x, "
                             f"last {now - t:.0f} s ago: {why}")
            if self._foreign_hb_at is not None and now - self._foreign_hb_at < OTHER_BENCH_NOTE_S:
                parts.append(f"another bench beats on this bus ({self.foreign_heartbeats} "
                             "heartbeats seen; the ECU rejects about half of each's)")
        return "; ".join(parts) or None

    def _apply(self, name: str, v: dict[str, Any], now: float) -> None:
        if name == "ECU_Status":
            self._status = v
            self._status_time = now
            self._status_gen += 1
        elif name == "ECU_CoilTemp":
            for i in range(1, 5):
                self._coil[i] = v[f"T_coil_est_cyl{i}_degC"]
            self._strategy = v["OptStrategy"]
        elif name == "ECU_RejectCounters":
            for sig, key in REJECT_SIGNALS.items():
                if sig in v:
                    self._rejects[key] = int(v[sig])
        elif name == "ECU_PulsePattern":
            cyl = int(v["Cylinder"])
            if self._partial.get(cyl):
                self.incomplete_groups += 1
            self._partial[cyl] = {"pattern": PulsePattern(v["t_p_o_us"], v["t_b_o_us"],
                                                          v["t_p_c_us"], v["t_b_c_us"])}
        elif name == "ECU_Energy":
            self._partial.setdefault(int(v["Cylinder"]), {}).update(w_open=v["W_open"],
                                                                    w_close=v["W_close"])
        elif name == "ECU_EnergyTrue":
            self._partial.setdefault(int(v["Cylinder"]), {}).update(
                w_open_true=v["W_open_true"], w_close_true=v["W_close_true"])
        elif name == "ECU_OptimiserState":
            cyl = int(v["Cylinder"])
            part = self._partial.pop(cyl, {})
            report = InjectionReport(
                cylinder=cyl, engine_cycle=int(v["EngineCycle"]), pattern=part.get("pattern"),
                w_open=part.get("w_open"), w_close=part.get("w_close"),
                w_open_true=part.get("w_open_true"), w_close_true=part.get("w_close_true"),
                iter_open=int(v["Iter_open"]), iter_close=int(v["Iter_close"]),
                state_open=v["OptState_open"], state_close=v["OptState_close"],
                reinit_reason_open=v["ReinitReason_open"],
                reinit_reason_close=v["ReinitReason_close"],
                complete="pattern" in part and "w_open" in part, rx_time=now)
            if not report.complete:
                self.incomplete_groups += 1
            self._latest[cyl] = report
            self._add_to_cycle(report)

    def _add_to_cycle(self, report: InjectionReport) -> None:
        """Group per-cylinder reports into engine cycles.

        A cycle closes when a report of another engine cycle arrives, or at once
        when it has as many cylinders as a full cycle had; that number is learned
        only from cycles whose start was seen (the client may join mid-cycle).
        """
        if self._cur_groups and report.engine_cycle != self._cur_cycle:
            self._emit_cycle(by_change=True)
        if not self._cur_groups:
            self._cur_cycle = report.engine_cycle
            self._cur_clean = self._seen_cycle_end
        self._cur_groups.append(report)
        if self._cylinders_per_cycle and len(self._cur_groups) >= self._cylinders_per_cycle:
            self._emit_cycle(by_change=False)

    def _emit_cycle(self, by_change: bool) -> None:
        if not self._cur_groups:
            return
        if by_change and self._cur_clean:
            self._cylinders_per_cycle = max(self._cylinders_per_cycle, len(self._cur_groups))
        self._seen_cycle_end = True
        cycle = CycleReport(self._cur_groups[0].engine_cycle, tuple(self._cur_groups))
        self._cur_groups = []
        self._cur_cycle = None
        for q in self._subscribers:
            if _put_drop_oldest(q, cycle):
                self.dropped_cycles += 1

    def _make_status(self) -> EcuStatus:
        st = self._status
        assert st is not None   # callers wait for the first status
        flags = {k[len(_FLAG_PREFIX):]: v == "active" for k, v in st.items()
                 if k.startswith(_FLAG_PREFIX)}
        return EcuStatus(
            state=st["ST_EcuState"], mode=st["ST_Mode"], ack_seq_no=int(st["ST_CmdAckSeqNo"]),
            ack_result=st["ST_CmdAckResult"], flags=flags,
            u_supply_meas_V=st["U_supply_meas_V"], p_gas_meas_bar=st["p_gas_meas_bar"],
            coil_temps_degC=tuple(self._coil.get(i) for i in range(1, 5)),
            strategy=self._strategy,
            reject_counters=dict(self._rejects), rx_time=self._status_time)

    def _silence_message(self, what: str) -> str:
        if self._bus_error is not None:
            return f"{what}: bus failed: {self._bus_error}"
        if self._last_ecu_frame is None:
            return (f"{what}: no ECU answering (no valid ECU frame received on "
                    f"{self.bus.channel_info}); is the emulator running on this bus?")
        return (f"{what}: the ECU has been silent for {self._clock() - self._last_ecu_frame:.1f} s")


def _put_drop_oldest(q: queue.Queue, item) -> bool:
    """Put without blocking; returns True if the oldest item had to be dropped."""
    try:
        q.put_nowait(item)
        return False
    except queue.Full:
        try:
            q.get_nowait()
        except queue.Empty:
            pass
        try:
            q.put_nowait(item)
        except queue.Full:
            pass
        return True


def _target(cylinder: int | None) -> str:
    if cylinder not in _TARGETS:
        raise ValueError(f"cylinder must be 1..4 or None (all), not {cylinder!r}")
    return _TARGETS[cylinder]


def _stop(stop: str | None) -> str:
    if stop not in _STOPS:
        raise ValueError(f"stop must be 'opening', 'closing' or None (both), not {stop!r}")
    return _STOPS[stop]
