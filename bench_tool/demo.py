"""``bench-tool demo``: an emulator and the bench in one process, on python-can's
virtual bus, through the real DBC.

The script (the paper's experiment of Fig. 11, four cylinders at once):

1. set the operating point (3000 rpm, 12 V, 9.3 bar) and let the eight
   optimisers converge from the look-up table;
2. drop the supply to 10 V: the fuzzy supervisor reinitialises every
   optimiser (reason ``supply_voltage``) and the energies fall again;
3. request a reinitialisation of cylinder 1 from the bench;
4. stop, and write the recording (every frame, ``.blf``) and the plots.

On a terminal it shows the live dashboard; otherwise it prints a plain-text
summary of each phase. It ends by itself (well within a minute).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import can
from rich.console import Console
from rich.live import Live

from .client import BenchClient, BenchError
from .dashboard import DashboardModel, render
from .recording import decode_frames, read_frames, record
from .recording_plot import collect, plot_recording


@dataclass(frozen=True)
class DemoConfig:
    out_dir: Path = Path("results/demo")
    speed: float = 1.0               #: emulated seconds per wall-clock second
    settle_cycles: int = 60          #: cycles to converge at each operating point
    seed: int = 7
    live: bool | None = None         #: None = live view only on a terminal


def _phase_summary(client, label: str) -> str:
    rows = []
    for c in range(1, 5):
        r = client.latest(c)
        if r is None:
            rows.append(f"  cyl {c}: no report")
            continue
        rows.append(f"  cyl {c}: W_open {r.w_open:.2e} (true {r.w_open_true:.2e}) "
                    f"W_close {r.w_close:.2e} (true {r.w_close_true:.2e}) "
                    f"states {r.state_open}/{r.state_close} reinit {r.reinit_reason_open}")
    return f"{label}\n" + "\n".join(rows)


def _wait_cycles(client, n: int) -> None:
    for i, _ in enumerate(client.cycle_reports(timeout_s=5.0)):
        if i + 1 >= n:
            return


def run(config: DemoConfig, console: Console) -> int:
    """Run the demo; returns the exit code."""
    Path(config.out_dir).mkdir(parents=True, exist_ok=True)
    # The emulator's own log (overrun warnings when the host is busy) would
    # scroll through the live view; its flags are on the dashboard anyway.
    # Restored at the end: the demo runs in the caller's process (tests, notebooks).
    emulator_log = logging.getLogger("ecu_emulator")
    level_before = emulator_log.level
    emulator_log.setLevel(logging.ERROR)
    try:
        return _run(config, console)
    finally:
        emulator_log.setLevel(level_before)


def _run(config: DemoConfig, console: Console) -> int:
    from ecu_emulator.can_node import CanNode
    from ecu_emulator.ecu import Ecu, EcuConfig, warm_up

    out = Path(config.out_dir)
    rec_path = out / "demo.blf"
    channel = f"bench-demo-{uuid.uuid4().hex[:8]}"
    live = console.is_terminal if config.live is None else config.live
    stop = threading.Event()
    t_start = time.monotonic()
    summaries: list[str] = []
    failure = ""

    with can.Bus(interface="virtual", channel=channel) as ecu_bus, \
            can.Bus(interface="virtual", channel=channel) as bench_bus, \
            can.Bus(interface="virtual", channel=channel) as rec_bus:
        ecu = Ecu(EcuConfig(n_engine_rpm=3000.0), seed=config.seed)
        warm_up(ecu.config)   # a fresh clone compiles the plant here, not in the node's first cycle
        node = CanNode(ecu, ecu_bus)
        emulator = threading.Thread(target=node.run, args=(stop,), kwargs={"speed": config.speed},
                                    name="emulator", daemon=True)
        recorder = threading.Thread(target=record, args=(rec_bus, rec_path), kwargs={"stop": stop},
                                    name="recorder", daemon=True)
        recorder.start()
        emulator.start()
        client = BenchClient(bench_bus)
        model = DashboardModel(client)
        model.operating_point.update(n_engine_rpm=3000, t_inj_us=4500, u_supply_V=12.0,
                                     p_gas_bar=9.3, T_coil_degC=58.7)
        model.start()
        view = Live(render(model.snapshot()), console=console, refresh_per_second=4,
                    transient=False) if live else None
        refresher = None
        if view is not None:
            view.start()

            def refresh() -> None:
                while not stop.wait(0.25):
                    view.update(render(model.snapshot()))
            refresher = threading.Thread(target=refresh, daemon=True)
            refresher.start()
        try:
            client.set_operating_point(**model.operating_point)
            client.set_mode("closed_loop_2d")
            model.note("operating point 3000 rpm, 12 V, 9.3 bar; closed loop 2-D")
            _wait_cycles(client, config.settle_cycles)
            summaries.append(_phase_summary(client, "1. converged at 12 V:"))

            model.operating_point["u_supply_V"] = 10.0
            client.set_operating_point(**model.operating_point)
            model.note("supply 12 V -> 10 V")
            client.wait_for(lambda: all((r := client.latest(c)) and r.reinit_reason_open == "supply_voltage"
                                        for c in range(1, 5)), timeout_s=10.0)
            model.note("supervisor reinitialised all optimisers (supply_voltage)")
            _wait_cycles(client, config.settle_cycles)
            summaries.append(_phase_summary(client, "2. after the supply step to 10 V:"))

            client.request_reinit(1)
            model.note("bench requested reinit of cylinder 1")
            client.wait_for(lambda: (r := client.latest(1)) and r.reinit_reason_open == "bench_request",
                            timeout_s=10.0)
            _wait_cycles(client, config.settle_cycles // 2)
            summaries.append(_phase_summary(client, "3. after the bench's reinit of cylinder 1:"))
        except BenchError as exc:
            failure = str(exc)
        finally:
            stop.set()
            model.stop()
            if view is not None:
                view.update(render(model.snapshot()))
                view.stop()
            client.close()
            emulator.join(timeout=5.0)
            recorder.join(timeout=5.0)

    for s in summaries:
        console.print(s)
    if failure:
        console.print(f"[red]demo stopped: {failure}[/red] (recording kept: {rec_path})")
        return 1
    frames = read_frames(rec_path)
    import cantools
    from .client import find_dbc
    db = cantools.database.load_file(str(find_dbc()), strict=True)
    plots = plot_recording(collect(decode_frames(frames, db)), out)
    console.print(f"recording: {rec_path} ({len(frames)} frames); plots: "
                  + ", ".join(str(p) for p in plots))
    console.print(f"demo finished in {time.monotonic() - t_start:.1f} s")
    return 0
