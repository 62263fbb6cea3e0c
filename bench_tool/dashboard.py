"""The live view of the bench: what all eight optimisers are doing.

``DashboardModel`` collects, in its own thread, what the bench client
receives (per cylinder and stop: pattern, energy trend, iteration, state,
reinitialisation reason; the ECU status; frame rates and errors). The view
functions turn a snapshot of it into rich renderables, which both
``bench-tool monitor`` (rich Live) and the interactive textual app show.
Rendering never waits for the bus, so the view stays responsive at any
engine speed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from rich.console import Group
from rich.table import Table
from rich.text import Text

SPARK = "▁▂▃▄▅▆▇█"
HISTORY = 40                    #: cycles kept per trend
BITS_PER_FRAME = 135            #: classic 8-byte 11-bit frame, worst-case stuffing (scripts/bus_load.py)


def sparkline(values, lo: float = 1e-6, hi: float = 1e-1) -> str:
    """A log-scale sparkline of energies (one character per cycle)."""
    out = []
    span = math.log10(hi) - math.log10(lo)
    for v in values:
        if v is None or not v > 0:
            out.append(" ")
            continue
        f = (math.log10(min(max(v, lo), hi)) - math.log10(lo)) / span
        out.append(SPARK[min(int(f * len(SPARK)), len(SPARK) - 1)])
    return "".join(out)


@dataclass
class Snapshot:
    """What the view shows, copied under the model's lock."""

    latest: dict
    trends: dict
    status: object | None
    status_error: str | None
    frames_per_s: float
    rx_errors: dict
    frames_rx: int
    bitrate: float
    operating_point: dict
    recording: str | None
    messages: list
    link: str | None = None


@dataclass
class DashboardModel:
    """Follows a ``BenchClient`` in a background thread."""

    client: object
    n_cylinders: int = 4
    bitrate: float = 500_000.0
    trends: dict = field(default_factory=dict)
    operating_point: dict = field(default_factory=dict)
    recording: str | None = None
    messages: deque = field(default_factory=lambda: deque(maxlen=6))

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._status = None
        self._status_error: str | None = None
        self._rate = 0.0
        for c in range(1, self.n_cylinders + 1):
            for stop in ("open", "close"):
                self.trends[(c, stop)] = deque(maxlen=HISTORY)
        self._threads = [threading.Thread(target=self._follow_cycles, daemon=True, name="dash-cycles"),
                         threading.Thread(target=self._follow_status, daemon=True, name="dash-status")]

    def start(self) -> "DashboardModel":
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2.0)

    def note(self, text: str) -> None:
        """A line for the view's message area (command results, errors)."""
        with self._lock:
            self.messages.append(f"{time.strftime('%H:%M:%S')} {text}")

    def _follow_cycles(self) -> None:
        from .client import BenchError
        while not self._stop.is_set():
            try:
                for cycle in self.client.cycle_reports(timeout_s=1.0):
                    with self._lock:
                        for rep in cycle.cylinders:
                            for stop in ("open", "close"):
                                trend = self.trends.get((rep.cylinder, stop))
                                if trend is not None:
                                    trend.append(getattr(rep, f"w_{stop}"))
                    if self._stop.is_set():
                        return
            except BenchError:
                self._stop.wait(0.2)

    def _follow_status(self) -> None:
        from .client import BenchError
        last_frames, last_t = self.client.frames_rx, time.monotonic()
        while not self._stop.wait(0.25):
            now = time.monotonic()
            frames = self.client.frames_rx
            rate = (frames - last_frames) / max(now - last_t, 1e-6)
            last_frames, last_t = frames, now
            try:
                status, error = self.client.status(), None
            except BenchError as exc:
                status, error = None, str(exc)
            with self._lock:
                self._rate = 0.7 * self._rate + 0.3 * rate if self._rate else rate
                self._status, self._status_error = status, error

    def snapshot(self) -> Snapshot:
        latest = {c: self.client.latest(c) for c in range(1, self.n_cylinders + 1)}
        with self._lock:
            return Snapshot(latest, {k: list(v) for k, v in self.trends.items()}, self._status,
                            self._status_error, self._rate, dict(self.client.rx_errors),
                            self.client.frames_rx, self.bitrate, dict(self.operating_point),
                            self.recording, list(self.messages), _link_note(self.client))


def _link_note(client) -> str | None:
    """The bus link's last event (``bench_tool.reconnect``) and the client's last
    resynchronisation, or None when nothing happened."""
    link = getattr(client.bus, "link", None)
    parts = [link.last_event] if link is not None and link.last_event else []
    note = getattr(client, "link_note", None)
    if note:
        parts.append(note)
    return "; ".join(parts) or None


def _fmt(v, spec: str = ".2e") -> str:
    return "-" if v is None else format(v, spec)


def render(snap: Snapshot):
    """The dashboard as one rich renderable."""
    table = Table(title="Optimisers (observer energy; trend over the last "
                        f"{HISTORY} cycles, log scale 1e-6..1e-1)", expand=True)
    for col in ("cyl", "stop", "t_p (us)", "t_b (us)", "W", "W true", "trend", "iter", "state",
                "last reinit"):
        table.add_column(col, no_wrap=True)
    for cyl, rep in snap.latest.items():
        for stop, label in (("open", "opening"), ("close", "closing")):
            if rep is None:
                table.add_row(str(cyl), label, *["-"] * 8)
                continue
            pat = rep.pattern
            tp = None if pat is None else (pat.t_p_o_us if stop == "open" else pat.t_p_c_us)
            tb = None if pat is None else (pat.t_b_o_us if stop == "open" else pat.t_b_c_us)
            table.add_row(str(cyl), label, _fmt(tp, ".0f"), _fmt(tb, ".0f"),
                          _fmt(getattr(rep, f"w_{stop}")), _fmt(getattr(rep, f"w_{stop}_true")),
                          sparkline(snap.trends.get((cyl, stop), [])),
                          str(getattr(rep, f"iter_{stop}")), getattr(rep, f"state_{stop}"),
                          getattr(rep, f"reinit_reason_{stop}"))
    st = snap.status
    if st is None:
        ecu = Text(f"ECU: no status ({snap.status_error or 'waiting'})", style="bold red")
    else:
        temps = " ".join(_fmt(t, ".0f") for t in st.coil_temps_degC)
        flags = ", ".join(sorted(st.active_flags)) or "none"
        ecu = Text(f"ECU {st.state}  mode {st.mode}  strategy {st.strategy or '?'}  supply {st.u_supply_meas_V:.2f} V  "
                   f"gas {st.p_gas_meas_bar:.2f} bar  coil temps {temps} degC  flags: {flags}  "
                   f"rejected by ECU: {dict(st.reject_counters)}")
    op = snap.operating_point
    bench = Text("bench sets: " + (", ".join(f"{k} {v:g}" for k, v in op.items()) or "(nothing yet)")
                 + (f"   recording to {snap.recording}" if snap.recording else ""))
    load = snap.frames_per_s * BITS_PER_FRAME / snap.bitrate * 100
    bus = Text(f"bus: {snap.frames_per_s:,.0f} frames/s received (~{load:.1f} % load at "
               f"{snap.bitrate / 1000:.0f} kbit/s), {snap.frames_rx} frames, errors seen by the bench: "
               f"{snap.rx_errors}")
    parts = [table, ecu, bench, bus]
    if snap.link:
        parts.append(Text(f"link: {snap.link}", style="bold yellow"))
    parts += [Text(m, style="dim") for m in snap.messages]
    return Group(*parts)


def render_text(snap: Snapshot) -> str:
    """The dashboard as plain text (for logs and non-terminal output)."""
    import io

    from rich.console import Console
    console = Console(width=140, file=io.StringIO(), color_system=None)
    console.print(render(snap))
    return console.file.getvalue()
