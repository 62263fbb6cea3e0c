"""The interactive bench session: the live dashboard plus keys and a command line.

Keys change the operating point the bench imposes (supply voltage, gas
pressure, coil temperature, engine speed), reinitialise one or all channels,
cycle the control mode and start/stop a recording; the command line takes
the same as words (``set u 10``, ``set p 9.3``, ``set t 80``, ``set n 6000``,
``set ti 4500``, ``reinit``, ``reinit 2 opening``, ``mode table_only``,
``strategy nelder_mead``, ``strategy spsa 2``, ``record run.blf``, ``stop``, ``quit``). Every request runs in a worker
thread, so a slow or silent ECU never freezes the view; its result appears in
the message lines under the dashboard.
"""

from __future__ import annotations

import can
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import Footer, Input, Static

from cng_contract import SearchStrategy

from .dashboard import DashboardModel, render

MODES = ("closed_loop_2d", "closed_loop_1d", "table_only", "off")
#: the contract's ``CMD_Strategy`` labels
STRATEGY_NAMES = tuple(s.label for s in SearchStrategy)
#: command-line and key names of the operating-point fields, with their step per key press
OP_FIELDS = {
    "u": ("u_supply_V", 0.5), "p": ("p_gas_bar", 0.5), "t": ("T_coil_degC", 10.0),
    "n": ("n_engine_rpm", 500.0), "ti": ("t_inj_us", 250.0),
}
DEFAULT_OP = {"n_engine_rpm": 3000.0, "t_inj_us": 4500.0, "u_supply_V": 12.0, "p_gas_bar": 9.3,
              "T_coil_degC": 58.7}


class DashboardView(Static, can_focus=True):
    """The live dashboard; focusable, so keys go to the app's bindings, not the command line."""


class BenchApp(App):
    """The bench session; ``client`` is a connected ``BenchClient``."""

    CSS = "#view { height: 1fr; } #cmd { dock: bottom; }"
    BINDINGS = [
        Binding("u", "step('u', -1)", "supply -"), Binding("U", "step('u', 1)", "supply +"),
        Binding("p", "step('p', -1)", "gas -"), Binding("P", "step('p', 1)", "gas +"),
        Binding("t", "step('t', -1)", "temp -"), Binding("T", "step('t', 1)", "temp +"),
        Binding("n", "step('n', -1)", "rpm -"), Binding("N", "step('n', 1)", "rpm +"),
        Binding("r", "reinit()", "reinit all"),
        Binding("1", "reinit(1)", "reinit 1", show=False), Binding("2", "reinit(2)", "reinit 2", show=False),
        Binding("3", "reinit(3)", "reinit 3", show=False), Binding("4", "reinit(4)", "reinit 4", show=False),
        Binding("m", "next_mode", "mode"), Binding("s", "toggle_record", "record"),
        Binding("colon", "focus_cmd", "command"), Binding("q", "quit", "quit"),
    ]

    def __init__(self, client, model: DashboardModel | None = None, record_path: str = "session.blf",
                 initial_op: dict | None = None, refresh_s: float = 0.25):
        super().__init__()
        self.client = client
        self.model = model or DashboardModel(client)
        self.model.operating_point.update(initial_op or DEFAULT_OP)
        self.mode_index = 0
        self.record_path = record_path
        self._recorder: can.Listener | None = None
        self._refresh_s = refresh_s

    def compose(self) -> ComposeResult:
        yield DashboardView(id="view")
        yield Input(placeholder="command: set u 10 | reinit [cyl] [opening|closing] | mode NAME | "
                                "record FILE | stop | quit", id="cmd")
        yield Footer()

    def on_mount(self) -> None:
        self.model.start()
        self.set_interval(self._refresh_s, self.refresh_view)
        self.refresh_view()
        self.query_one("#view", DashboardView).focus()

    def refresh_view(self) -> None:
        self.query_one("#view", Static).update(render(self.model.snapshot()))

    # ----------------------------------------------------------------- requests

    def _request(self, what: str, fn) -> None:
        """Run a blocking client call in a worker; report its result."""
        def work() -> None:
            try:
                fn()
            except Exception as exc:  # every client error becomes one message line
                self.model.note(f"{what}: FAILED: {exc}")
            else:
                self.model.note(f"{what}: ok")
        self.run_worker(work, thread=True, group="requests")

    def set_op(self, **values: float) -> None:
        self.model.operating_point.update(values)
        op = dict(self.model.operating_point)
        self._request("set " + ", ".join(f"{k}={v:g}" for k, v in values.items()),
                      lambda: self.client.set_operating_point(**op))

    def action_step(self, key: str, sign: int) -> None:
        name, step = OP_FIELDS[key]
        self.set_op(**{name: round(self.model.operating_point[name] + sign * step, 3)})

    def action_reinit(self, cylinder: int | None = None, stop: str | None = None) -> None:
        self._request(f"reinit {'all' if cylinder is None else cylinder} {stop or 'both'}",
                      lambda: self.client.request_reinit(cylinder, stop))

    def action_next_mode(self) -> None:
        self.mode_index = (self.mode_index + 1) % len(MODES)
        mode = MODES[self.mode_index]
        self._request(f"mode {mode}", lambda: self.client.set_mode(mode))

    def action_toggle_record(self) -> None:
        if self._recorder is None:
            self.start_recording(self.record_path)
        else:
            self.stop_recording()

    def start_recording(self, path: str) -> None:
        from .recording import RecordingError, RecordingListener
        try:
            self._recorder = RecordingListener(path)   # on disk within 1 s, readable after a crash
        except RecordingError as exc:
            self.model.note(f"record: FAILED: {exc}")
            return
        self.client.add_listener(self._recorder)
        self.model.recording = path
        self.model.note(f"recording to {path}")

    def stop_recording(self) -> None:
        if self._recorder is None:
            return
        from .recording import RecordingError
        self.client.remove_listener(self._recorder)
        try:
            self._recorder.stop()
        except RecordingError as exc:
            self.model.note(f"record: FAILED: {exc}")
        if self._recorder.error:
            self.model.note(f"record: FAILED: {self._recorder.error}")
        self.model.note(f"recording stopped: {self.model.recording}")
        self._recorder, self.model.recording = None, None

    def action_focus_cmd(self) -> None:
        self.query_one("#cmd", Input).focus()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.input.value = ""
        self.run_command(event.value)
        self.query_one("#view").focus()

    def run_command(self, line: str) -> None:
        """Execute one command-line command (see the module docstring)."""
        words = line.split()
        if not words:
            return
        cmd, args = words[0].lower(), words[1:]
        try:
            if cmd == "set" and len(args) == 2 and args[0] in OP_FIELDS:
                self.set_op(**{OP_FIELDS[args[0]][0]: float(args[1])})
            elif cmd == "reinit" and len(args) <= 2:
                cyl = int(args[0]) if args and args[0] != "all" else None
                self.action_reinit(cyl, args[1] if len(args) > 1 else None)
            elif cmd == "mode" and len(args) == 1 and args[0] in MODES:
                self.mode_index = MODES.index(args[0])
                self._request(f"mode {args[0]}", lambda: self.client.set_mode(args[0]))
            elif cmd == "strategy" and 1 <= len(args) <= 2 and args[0] in STRATEGY_NAMES:
                name = args[0]
                cyl = int(args[1]) if len(args) > 1 and args[1] != "all" else None
                self._request(f"strategy {name}", lambda: self.client.set_strategy(name, cyl))
            elif cmd == "record" and len(args) <= 1:
                self.stop_recording()
                self.start_recording(args[0] if args else self.record_path)
            elif cmd == "stop":
                self.stop_recording()
            elif cmd in ("quit", "exit"):
                self.exit()
            else:
                self.model.note(f"unknown command {line!r} (set u|p|t|n|ti VALUE, reinit [cyl] "
                                "[opening|closing], mode NAME, strategy NAME [cyl], record FILE, stop, "
                                "quit)")
        except ValueError:
            self.model.note(f"bad number in {line!r}")

    def on_unmount(self) -> None:
        self.stop_recording()
        self.model.stop()
