"""``bench-tool``: the bench engineer's command line.

Exit codes: 0 success, 1 a check or expectation failed, 2 usage error or bad
input (bad file, bad argument), 3 no ECU answering / bus unavailable.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import can.cli
import can.util
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from cng_contract import SearchStrategy

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NO_ECU = 0, 1, 2, 3


def _progress(console: Console) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console, transient=True)


def _bus_config(args: argparse.Namespace) -> dict:
    """The bus configuration python-can will use (arguments over environment over files)."""
    given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate")
             if getattr(args, k, None) is not None}
    given.update(getattr(args, "bus_kwargs", None) or {})
    return dict(can.util.load_config(config=given))


def _open_bus(args: argparse.Namespace, console: Console, reconnect: bool = False) -> can.BusABC | None:
    """The bus from python-can's own arguments, config files and environment,
    refused if its frames could leave this host (``bench_tool.transport``).
    A ``remote`` channel gets the token (``?token=`` or ``--remote-token-file``)
    in the form python-can-remote's client sends; with ``reconnect`` a remote
    bus is re-opened when its server goes away (``bench_tool.reconnect``)."""
    from .transport import TransportPolicyError, check_loopback_bus, client_channel, read_token_file
    try:
        config = _bus_config(args)
        check_loopback_bus(config, getattr(args, "allow_non_loopback", False))
        if config.get("interface") == "remote":
            token_file = getattr(args, "remote_token_file", None)
            token = read_token_file(token_file) if token_file else None
            args.channel = client_channel(str(config.get("channel") or ""), token)
    except TransportPolicyError:
        raise                 # a usage error: main() says it and exits 2
    except Exception as exc:  # python-can raises many types for an unusable configuration
        console.print(f"[red]cannot open the CAN bus: {exc}[/red]")
        return None
    try:
        if reconnect and config.get("interface") == "remote":
            from .reconnect import ReconnectingBus
            return ReconnectingBus(lambda: can.cli.create_bus_from_namespace(args))
        return can.cli.create_bus_from_namespace(args)
    except Exception as exc:  # python-can raises many types for an unavailable bus
        console.print(f"[red]cannot open the CAN bus: {exc}[/red]")
        return None


def _add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's bus arguments plus the loopback policy and the remote token."""
    can.cli.add_bus_arguments(parser)
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="allow a remote bus off this host and udp_multicast with hop_limit > 0")
    parser.add_argument("--remote-token-file", metavar="PATH",
                        help="shared secret of the emulator's remote server (file readable "
                             "by its owner only; or give ?token= in the channel URL)")


def _cmd_record(args: argparse.Namespace, console: Console) -> int:
    """Record until --duration/--max-frames/Ctrl-C; frames are on disk within 1 s
    (see ``bench_tool.recording``). Exit 2: the file cannot be created, 1: a
    write failed part-way (the frames synced before stay readable), 3: no bus."""
    from .recording import CrashSafeWriter, RecordingError, RecordingWriteError, record
    try:
        CrashSafeWriter(args.file).abort()   # a bad path fails before the bus is opened
    except RecordingError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_USAGE
    bus = _open_bus(args, console, reconnect=True)
    if bus is None:
        return EXIT_NO_ECU
    stop = _stop_on_sigterm()
    try:
        console.print(f"recording to {args.file} (Ctrl-C to stop)")
        stats = record(bus, args.file, stop=stop, duration_s=args.duration,
                       max_frames=args.max_frames)
    except RecordingWriteError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_FAILED
    except RecordingError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_USAGE
    except KeyboardInterrupt:
        console.print("stopped")
        return EXIT_OK
    finally:
        bus.shutdown()
    console.print(f"{stats.frames} frames in {stats.duration_s:.1f} s written to {stats.path}")
    return EXIT_OK


def _stop_on_sigterm():
    """An event set by SIGTERM, so a terminated recorder closes its file."""
    import signal
    import threading
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def _read_recording(args: argparse.Namespace, console: Console):
    """The frames of ``args.file``, or None after one message; a truncated file
    (a recorder killed mid-way) gives its complete frames and one warning on stderr."""
    from .recording import RecordingError, read_recording
    try:
        recording = read_recording(args.file)
    except RecordingError as exc:
        console.print(f"[red]{exc}[/red]")
        return None
    if recording.end_note:
        print(f"warning: {recording.end_note}", file=sys.stderr)
    return recording.frames


def _cmd_replay(args: argparse.Namespace, console: Console) -> int:
    from .recording import replay
    frames = _read_recording(args, console)
    if frames is None:
        return EXIT_USAGE
    bus = _open_bus(args, console)
    if bus is None:
        return EXIT_NO_ECU
    try:
        with _progress(console) as progress:
            task = progress.add_task(f"replaying {args.file}", total=len(frames))
            sent = replay(frames, bus, speed=None if args.fast else args.speed,
                          on_frame=lambda n: progress.update(task, completed=n))
    except KeyboardInterrupt:
        console.print("stopped")
        return EXIT_OK
    except can.CanError as exc:
        console.print(f"[red]sending failed: {exc}[/red]")
        return EXIT_FAILED
    finally:
        bus.shutdown()
    console.print(f"{sent} frames replayed")
    return EXIT_OK


def _load_dbc(args: argparse.Namespace, console: Console):
    import cantools
    from .client import find_dbc
    try:
        return cantools.database.load_file(str(find_dbc(args.dbc)), strict=True)
    except (FileNotFoundError, OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        console.print(f"[red]cannot load the DBC: {exc}[/red]")
        return None


def _read_and_decode(args: argparse.Namespace, console: Console):
    """(frames, decoded frames) of ``args.file`` through the DBC, or None after one message."""
    from .recording import decode_frames
    frames = _read_recording(args, console)
    if frames is None:
        return None
    db = _load_dbc(args, console)
    if db is None:
        return None
    return frames, decode_frames(frames, db)


def _cmd_decode(args: argparse.Namespace, console: Console) -> int:
    import json
    loaded = _read_and_decode(args, console)
    if loaded is None:
        return EXIT_USAGE
    frames, decoded = loaded
    n_bad = 0
    for fr in decoded:
        if fr.error:
            n_bad += 1
        if args.json:
            print(json.dumps({"t": fr.timestamp, "id": fr.arbitration_id, "name": fr.name,
                              "signals": {k: (v if isinstance(v, (int, float)) else str(v))
                                          for k, v in (fr.signals or {}).items()},
                              "error": fr.error, "data": fr.data.hex()}))
        elif fr.error:
            print(f"{fr.timestamp:14.6f} 0x{fr.arbitration_id:03X} {fr.name or '?'}: {fr.error} "
                  f"[{fr.data.hex(' ')}]")
        else:
            sig = " ".join(f"{k}={v}" for k, v in fr.signals.items())
            print(f"{fr.timestamp:14.6f} 0x{fr.arbitration_id:03X} {fr.name}: {sig}")
    if not args.json:
        console.print(f"{len(frames)} frames, {n_bad} not decodable through the DBC")
    return EXIT_OK


def _cmd_plot(args: argparse.Namespace, console: Console) -> int:
    from .recording_plot import collect, plot_recording
    loaded = _read_and_decode(args, console)
    if loaded is None:
        return EXIT_USAGE
    series = collect(loaded[1])
    if not series:
        console.print(f"[red]{args.file}: no per-injection reports (ECU_Energy, ECU_PulsePattern) in it[/red]")
        return EXIT_FAILED
    for path in plot_recording(series, args.out_dir):
        console.print(f"wrote {path}")
    # one simulated event of the default injector with the last recorded pattern
    # of the first cylinder, against no brake pulses (the paper's Figs. 6 and 8)
    from ecu_emulator.plant import DrivePattern, default_injector, simulate_event

    from .plots import plot_transients
    cyl = min(series)
    last = {k: series[cyl].array(k) for k in ("t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us")}
    if all(v.size for v in last.values()):
        p = [float(last[k][-1]) * 1e-6 for k in ("t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us")]
        try:
            braked = simulate_event(default_injector(), pattern=DrivePattern().with_brakes(*p))
        except ValueError as exc:
            console.print(f"no simulated event: the recorded pattern does not fit the default pulse ({exc})")
        else:
            free = simulate_event(default_injector())
            path = plot_transients([free, braked], ["without brake pulses",
                                                    f"last recorded pattern of cylinder {cyl}"],
                                   Path(args.out_dir) / "transients.png",
                                   title="Simulated event of the default injector")
            console.print(f"wrote {path}")
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace, console: Console) -> int:
    from . import plant_demo
    from .demo import DemoConfig, run
    code = run(DemoConfig(out_dir=Path(args.out_dir), speed=args.speed,
                          live=None if not args.plain else False), console)
    # the simulated transients of one event, like the paper's Figs. 6 and 8
    return code or plant_demo.run(Path(args.out_dir), console)


def _run_client(bus: can.BusABC, args: argparse.Namespace, console: Console, work,
                one_shot: bool = False) -> int:
    """Run ``work(client)`` with a BenchClient on ``bus``; bench errors become one message
    and an exit code (3 no ECU, 1 rejected or failed, 2 bad input). A ``one_shot``
    command sends no heartbeat while another bench (a dashboard) keeps the ECU alive:
    two benches' heartbeats interleaved are half rejected by the ECU's counter check."""
    from .client import BenchClient, BenchError, CommandRejected, NoEcuResponse
    try:
        with BenchClient(bus, args.dbc, response_timeout_s=args.timeout,
                         yield_heartbeat=one_shot) as client:
            if hasattr(bus, "on_reconnect"):   # a ReconnectingBus (see _open_bus)
                bus.on_reconnect = lambda: client.resync("bus reconnected")
            return int(work(client) or 0)
    except NoEcuResponse as exc:
        console.print(f"[red]no ECU answering: {exc}[/red]")
        return EXIT_NO_ECU
    except CommandRejected as exc:
        console.print(f"[red]rejected by the ECU: {exc}[/red]")
        return EXIT_FAILED
    except BenchError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_FAILED
    except (ValueError, FileNotFoundError) as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_USAGE


def _with_client(args: argparse.Namespace, console: Console, work, reconnect: bool = False,
                 one_shot: bool = False) -> int:
    """Open the bus from python-can's arguments and run ``work(client)`` on it
    (``one_shot``: see :func:`_run_client`)."""
    bus = _open_bus(args, console, reconnect=reconnect)
    if bus is None:
        return EXIT_NO_ECU
    try:
        return _run_client(bus, args, console, work, one_shot=one_shot)
    finally:
        bus.shutdown()


def _cmd_set(args: argparse.Namespace, console: Console) -> int:
    values = {k: getattr(args, k) for k in ("n_engine_rpm", "t_inj_us", "u_supply_V", "p_gas_bar",
                                            "T_coil_degC") if getattr(args, k) is not None}
    if not values:
        console.print("[red]set: give at least one of --rpm --t-inj --supply --gas --temp[/red]")
        return EXIT_USAGE

    def work(client):
        client.set_operating_point(**values)
        console.print("operating point acknowledged (ECU running): "
                      + ", ".join(f"{k}={v:g}" for k, v in values.items()))
    return _with_client(args, console, work, one_shot=True)


def _cmd_reinit(args: argparse.Namespace, console: Console) -> int:
    def work(client):
        ack = client.request_reinit(args.cylinder, args.stop)
        console.print(f"reinitialisation acknowledged (seq {ack.seq_no}, {ack.latency_s * 1e3:.0f} ms)")
    return _with_client(args, console, work, one_shot=True)


def _cmd_mode(args: argparse.Namespace, console: Console) -> int:
    def work(client):
        ack = client.set_mode(args.mode)
        console.print(f"mode {args.mode} acknowledged (seq {ack.seq_no})")
    return _with_client(args, console, work, one_shot=True)


def _cmd_strategy(args: argparse.Namespace, console: Console) -> int:
    def work(client):
        ack = client.set_strategy(args.strategy, args.cylinder, args.stop)
        where = "all cylinders" if args.cylinder is None else f"cylinder {args.cylinder}"
        console.print(f"strategy {args.strategy} on {where}, {args.stop or 'both'} stop(s) "
                      f"acknowledged (seq {ack.seq_no})")
    return _with_client(args, console, work, one_shot=True)


def _cmd_pattern(args: argparse.Namespace, console: Console) -> int:
    def work(client):
        if args.clear:
            client.clear_manual_pattern(args.cylinder)
            console.print("manual override cleared")
            return EXIT_OK
        if None in (args.t_p_o, args.t_b_o, args.t_p_c, args.t_b_c):
            console.print("[red]pattern: give --t-p-o --t-b-o --t-p-c --t-b-c (us) or --clear[/red]")
            return EXIT_USAGE
        client.set_manual_pattern(args.cylinder, args.t_p_o, args.t_b_o, args.t_p_c, args.t_b_c)
        console.print("manual pattern accepted")
        return EXIT_OK
    return _with_client(args, console, work, one_shot=True)


def _cmd_scenario(args: argparse.Namespace, console: Console) -> int:
    from .scenario import ScenarioError, ScenarioRunner, load_scenario, report_table
    try:
        scenario = load_scenario(args.file)
    except ScenarioError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_USAGE

    def work(client):
        with _progress(console) as progress:
            task = progress.add_task(f"scenario {scenario.name}", total=len(scenario.steps))
            runner = ScenarioRunner(client, on_progress=lambda i, s: progress.update(
                task, completed=i - 1, description=f"{scenario.name}: {s}"))
            report = runner.run(scenario)
            progress.update(task, completed=len(scenario.steps))
        console.print(report_table(report))
        return EXIT_OK if report.ok else EXIT_FAILED
    if args.embedded:
        return _embedded(args, console, work)
    return _with_client(args, console, work)


def _embedded(args: argparse.Namespace, console: Console, work) -> int:
    """Run ``work(client)`` against an emulator started in this process on a virtual bus."""
    import threading
    import uuid

    from ecu_emulator.can_node import CanNode
    from ecu_emulator.ecu import Ecu, EcuConfig, warm_up

    channel = f"bench-embedded-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()
    config = EcuConfig()
    warm_up(config)   # else the first engine cycle (numba) can outlast the bench's timeout
    with can.Bus(interface="virtual", channel=channel) as ecu_bus, \
            can.Bus(interface="virtual", channel=channel) as bench_bus:
        node = CanNode(Ecu(config, seed=args.seed), ecu_bus)
        thread = threading.Thread(target=node.run, args=(stop,), kwargs={"speed": args.speed},
                                  daemon=True)
        thread.start()
        try:
            return _run_client(bench_bus, args, console, work)
        finally:
            stop.set()
            thread.join(timeout=5.0)


def _bitrate(args: argparse.Namespace, dbc_bitrate: int) -> int:
    """Bus bit rate [bit/s]: ``-b``, else python-can's configuration
    (``CAN_BITRATE``, its config files), else the DBC's ``Baudrate``."""
    given = getattr(args, "bitrate", None)   # python-can's arguments default to "not given"
    if given:
        return int(given)
    for config in (can.util.load_environment_config(), can.util.load_file_config()):
        if config.get("bitrate"):
            return int(config["bitrate"])
    return dbc_bitrate


def _cmd_monitor(args: argparse.Namespace, console: Console) -> int:
    from rich.live import Live

    from .dashboard import DashboardModel, render, render_text

    def work(client):
        model = DashboardModel(client, bitrate=float(_bitrate(args, client.contract.bitrate))).start()
        t0 = time.monotonic()
        try:
            if console.is_terminal and not args.plain:
                with Live(render(model.snapshot()), console=console, refresh_per_second=args.rate) as live:
                    while args.duration is None or time.monotonic() - t0 < args.duration:
                        time.sleep(1.0 / args.rate)
                        live.update(render(model.snapshot()))
            else:
                while args.duration is None or time.monotonic() - t0 < args.duration:
                    time.sleep(1.0)
                print(render_text(model.snapshot()))
        except KeyboardInterrupt:
            pass
        finally:
            model.stop()
        return EXIT_OK
    return (_embedded(args, console, work) if args.embedded
            else _with_client(args, console, work, reconnect=True))


def _cmd_interactive(args: argparse.Namespace, console: Console) -> int:
    from .interactive import BenchApp

    def work(client):
        BenchApp(client, record_path=args.record_to).run()
        return EXIT_OK
    return (_embedded(args, console, work) if args.embedded
            else _with_client(args, console, work, reconnect=True))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bench-tool", description="Bench tool for CNG injector ECUs.")
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="emulator + bench in this process on a virtual bus: "
                                       "a scripted session with the live view")
    demo.add_argument("--out-dir", default="results/demo", help="where plots and recordings go")
    demo.add_argument("--speed", type=float, default=1.0, help="emulated s per wall-clock s")
    demo.add_argument("--plain", action="store_true", help="plain-text summary, no live view")
    demo.set_defaults(handler=_cmd_demo)

    def bench_command(name: str, help_text: str, embedded: bool = False) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--dbc", help="DBC file (default: the project's dbc/cng_injector.dbc)")
        p.add_argument("--timeout", type=float, default=None,
                       help="seconds to wait for the ECU before giving up "
                            "(default: three ECU_Status timeouts of the DBC, 1.5 s)")
        _add_bus_arguments(p)
        if embedded:
            p.add_argument("--embedded", action="store_true",
                           help="start an emulator in this process on a virtual bus")
            p.add_argument("--speed", type=float, default=None,
                           help="embedded emulator: emulated s per wall-clock s (default: as fast as possible)")
            p.add_argument("--seed", type=int, default=0)
        return p

    p = bench_command("set", "set the operating point and wait until the ECU runs it "
                           "(a bench that has not set one yet must give --rpm and --t-inj)")
    p.add_argument("--rpm", dest="n_engine_rpm", type=float)
    p.add_argument("--t-inj", dest="t_inj_us", type=float, help="injection duration [us]")
    p.add_argument("--supply", dest="u_supply_V", type=float, help="[V]")
    p.add_argument("--gas", dest="p_gas_bar", type=float, help="[bar]")
    p.add_argument("--temp", dest="T_coil_degC", type=float, help="coil temperature [degC]")
    p.set_defaults(handler=_cmd_set)
    p = bench_command("reinit", "reinitialise optimisers from the look-up table")
    p.add_argument("--cylinder", type=int, choices=(1, 2, 3, 4))
    p.add_argument("--stop", choices=("opening", "closing", "both"))
    p.set_defaults(handler=_cmd_reinit)
    p = bench_command("mode", "switch the control mode")
    p.add_argument("mode", choices=("closed_loop_2d", "closed_loop_1d", "table_only", "off"))
    p.set_defaults(handler=_cmd_mode)
    p = bench_command("strategy", "switch the search strategy of the optimisers (fresh ones, "
                                  "from the look-up table)")
    p.add_argument("strategy", choices=[s.label for s in SearchStrategy])
    p.add_argument("--cylinder", type=int, choices=(1, 2, 3, 4))
    p.add_argument("--stop", choices=("opening", "closing", "both"))
    p.set_defaults(handler=_cmd_strategy)
    p = bench_command("pattern", "manual pulse-pattern override (us), or --clear")
    p.add_argument("--cylinder", type=int, choices=(1, 2, 3, 4))
    for flag in ("--t-p-o", "--t-b-o", "--t-p-c", "--t-b-c"):
        p.add_argument(flag, type=float)
    p.add_argument("--clear", action="store_true")
    p.set_defaults(handler=_cmd_pattern)
    p = bench_command("scenario", "run a TOML scenario; exit code says whether every expectation held",
                      embedded=True)
    p.add_argument("file")
    p.set_defaults(handler=_cmd_scenario)
    p = bench_command("monitor", "live dashboard of all optimisers", embedded=True)
    p.add_argument("--rate", type=float, default=4.0, help="redraws per second")
    p.add_argument("--duration", type=float, help="end after this many seconds")
    p.add_argument("--plain", action="store_true", help="print one text snapshot at the end")
    p.set_defaults(handler=_cmd_monitor)
    p = bench_command("interactive", "dashboard with keys and a command line (textual)", embedded=True)
    p.add_argument("--record-to", default="session.blf", help="file for the record key")
    p.set_defaults(handler=_cmd_interactive)

    rec = sub.add_parser("record", help="record every frame on the bus (format by suffix)")
    rec.add_argument("file", help="output: .asc, .blf, .csv, .log, .trc or .mf4 (with asammdf)")
    rec.add_argument("--duration", type=float, help="stop after this many seconds")
    rec.add_argument("--max-frames", type=int, help="stop after this many frames")
    _add_bus_arguments(rec)
    rec.set_defaults(handler=_cmd_record)

    rep = sub.add_parser("replay", help="play a recording back onto a bus (python-can's formats)")
    rep.add_argument("file")
    rep.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    rep.add_argument("--fast", action="store_true", help="as fast as possible")
    _add_bus_arguments(rep)
    rep.set_defaults(handler=_cmd_replay)

    dec = sub.add_parser("decode", help="print a recording decoded through the DBC")
    dec.add_argument("file")
    dec.add_argument("--dbc", help="DBC file (default: the project's dbc/cng_injector.dbc)")
    dec.add_argument("--json", action="store_true", help="one JSON object per frame")
    dec.set_defaults(handler=_cmd_decode)

    plot = sub.add_parser("plot", help="PNG plots of energies and pulse patterns from a recording")
    plot.add_argument("file")
    plot.add_argument("--dbc")
    plot.add_argument("--out-dir", default="results/plots")
    plot.set_defaults(handler=_cmd_plot)
    from .identify_cli import add_identify_subcommands
    add_identify_subcommands(sub)
    from .fleet_cli import add_fleet_subcommand
    add_fleet_subcommand(sub)
    return ap


_OWN_PACKAGES = ("bench_tool", "ecu_emulator", "cng_contract")
#: pip names of the dependencies whose import name differs
_DISTRIBUTIONS = {"e2e": "autosar-e2e", "can": "python-can", "can_remote": "python-can-remote"}


def main(argv: list[str] | None = None) -> int:
    console = Console() if sys.stdout.isatty() else Console(width=120)
    args = build_parser().parse_args(argv)
    from .transport import TransportPolicyError
    try:
        return int(args.handler(args, console) or 0)
    except TransportPolicyError as exc:
        console.print(f"[red]{exc}[/red]")
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        if not exc.name or exc.name.split(".")[0] in _OWN_PACKAGES:
            raise   # a bug here, not a missing dependency: the traceback is the report
        top = exc.name.split(".")[0]
        console.print(f"[red]{args.command}: needs the Python package "
                      f"{_DISTRIBUTIONS.get(top, top)}, which is not installed "
                      f"(module {exc.name!r} not found)[/red]")
        return EXIT_USAGE
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
