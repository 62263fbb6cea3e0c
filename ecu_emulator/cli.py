"""``ecu-emulator``: the emulated injector ECU as a process on a CAN bus.

Start it once; any CAN tool, or ``bench_tool.client``, talks to it over the bus
defined by ``dbc/cng_injector.dbc``::

    # in-process virtual bus, served to other processes on 127.0.0.1:54701
    ecu-emulator --interface virtual --channel ecu --serve-remote
    # bench in another process:  can.Bus(interface="remote", channel="ws://127.0.0.1:54701/")

    # real or virtual SocketCAN device
    ecu-emulator --interface socketcan --channel can0

    # host-local UDP multicast (python-can's own interface; needs msgpack)
    ecu-emulator --interface udp_multicast --channel 239.74.163.2 --bus-kwargs hop_limit=0

Bus options are python-can's own (``can.cli.add_bus_arguments``); what is not
given comes from python-can's configuration (``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE``, ``~/.canrc``, ``/etc/can.conf``).

Loopback only by default: ``--serve-remote`` binds 127.0.0.1 unless told
otherwise, and any non-loopback address needs ``--allow-non-loopback``;
``udp_multicast`` needs ``hop_limit=0`` (frames never leave the host) unless
``--allow-non-loopback``. (python-can binds its multicast socket on all
interfaces; with ``hop_limit=0`` nothing is sent off the host.) The remote
server's trace web page refuses paths with ``..`` (python-can-remote 0.3
would serve any file the process can read). Each remote client gets its own
virtual bus on the emulator's channel; the client cannot choose another
interface or channel.

Timing: real time by default (engine cycles follow the engine speed);
``--speed X`` runs X times faster (or slower), ``--fast`` as fast as the CPU
allows. Receive timeouts (heartbeat, flood spacing) always use the wall
clock, because the bench does.

Stops by itself after ``--cycles N`` engine cycles or ``--duration S``
wall-clock seconds, and cleanly on SIGINT or SIGTERM.

Exit codes:
  0  stopped normally (limit reached, SIGINT or SIGTERM)
  1  runtime error (the emulation failed)
  2  usage error (bad option or combination, no CAN interface configured)
  3  the CAN bus or the remote server could not be opened
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import socket
import sys
import threading
import time

import can
import can.cli

log = logging.getLogger("ecu_emulator.cli")

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_BUS = 0, 1, 2, 3
DEFAULT_REMOTE = "127.0.0.1:54701"


class UsageError(Exception):
    """A bad option or combination (exit 2)."""


class BusOpenError(Exception):
    """The bus or the remote server could not be opened (exit 3)."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (python-can's bus arguments plus the emulator's own)."""
    doc = __doc__.split("\n\n", 1)
    parser = argparse.ArgumentParser(
        prog="ecu-emulator", description=doc[0],
        epilog=doc[1] if len(doc) > 1 else None,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    can.cli.add_bus_arguments(parser)
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="emulated seconds per wall-clock second (default 1: real time)")
    timing.add_argument("--fast", action="store_true", help="run as fast as possible")
    parser.add_argument("--cycles", type=int, metavar="N", help="stop after N engine cycles")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S wall-clock seconds")
    parser.add_argument("--serve-remote", nargs="?", const=DEFAULT_REMOTE, metavar="HOST:PORT",
                        help="serve the emulator's virtual bus to other processes through "
                             "python-can-remote (default %(const)s; port 0 = any free port, "
                             "printed on stdout)")
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="allow --serve-remote on a non-loopback address and udp_multicast "
                             "with hop_limit > 0")
    parser.add_argument("--seed", type=int, default=0, help="seed of the emulated plant (default 0)")
    parser.add_argument("--no-true-energy", action="store_true",
                        help="do not send ECU_EnergyTrue (behave like a real ECU)")
    parser.add_argument("--dbc", metavar="PATH", help="CAN contract (default: the repository's dbc/)")
    parser.add_argument("--log-level", default="info",
                        choices=["debug", "info", "warning", "error"], help="default info")
    return parser


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (IPv4 or a name) -> (host, port). Raises UsageError."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise UsageError(f"--serve-remote expects HOST:PORT, not {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise UsageError(f"--serve-remote: bad port {port_text!r}") from None
    if not 0 <= port <= 65535:
        raise UsageError(f"--serve-remote: port {port} out of range")
    return host, port


def is_loopback(host: str) -> bool:
    """True if every address ``host`` resolves to is a loopback address."""
    try:
        infos = socket.getaddrinfo(host, None, family=socket.AF_INET)
    except socket.gaierror:
        return False
    addresses = {info[4][0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a).is_loopback for a in addresses)


def _effective_bus_config(ns: argparse.Namespace) -> dict:
    """The bus configuration python-can will use (arguments over env over files)."""
    given = {k: getattr(ns, k) for k in ("interface", "channel", "bitrate") if k in ns}
    given.update(getattr(ns, "bus_kwargs", {}) or {})
    try:
        return dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as exc:
        raise UsageError(f"no usable CAN interface configured ({exc}); give --interface, "
                         "or set CAN_INTERFACE or ~/.canrc") from None


def check_options(ns: argparse.Namespace) -> dict:
    """Validate option combinations; returns the effective bus config. Raises UsageError."""
    if not ns.fast and not ns.speed > 0:
        raise UsageError("--speed must be > 0")
    if ns.cycles is not None and ns.cycles <= 0:
        raise UsageError("--cycles must be > 0")
    if ns.duration is not None and not ns.duration > 0:
        raise UsageError("--duration must be > 0")
    config = _effective_bus_config(ns)
    interface = config.get("interface")
    if interface == "udp_multicast" and not ns.allow_non_loopback:
        hop_limit = config.get("hop_limit")
        if hop_limit is None or int(hop_limit) != 0:
            raise UsageError("udp_multicast must stay on this host: add --bus-kwargs hop_limit=0 "
                             "(or --allow-non-loopback)")
    if ns.serve_remote is not None:
        if interface != "virtual":
            raise UsageError("--serve-remote serves the emulator's virtual bus: use --interface virtual")
        host, _ = parse_host_port(ns.serve_remote)
        if not is_loopback(host) and not ns.allow_non_loopback:
            raise UsageError(f"--serve-remote {host} is not a loopback address; "
                             "add --allow-non-loopback to expose the bus to the network")
    return config


def _remote_server(host: str, port: int, bus_config: dict):
    """A python-can-remote server on (host, port) that opens ``bus_config`` per client.

    The stock handler also serves a trace web page from its package folder by
    joining the raw request path, which lets ``..`` escape the folder; ours
    refuses such paths. A client that goes away without closing (a tool
    killed or quit) ends its connection with one log line instead of the
    stock protocol's tracebacks, and its bus is shut down.
    """
    from can_remote.server import ClientRequestHandler, RemoteServer, RemoteServerProtocol
    from can_remote.websocket import WebSocket, get_accept_key

    class QuietProtocol(RemoteServerProtocol):
        def send_msg(self, msg):
            try:
                super().send_msg(msg)
            except OSError as exc:    # BrokenPipe, ConnectionReset: the client is gone
                if self.running:
                    log.info("remote client gone: %s", exc)
                self.running = False

        def terminate(self, exc):
            try:
                super().terminate(exc)
            except OSError:           # closing a socket the peer already reset
                pass

    class SafeHandler(ClientRequestHandler):
        def send_trace_webpage(self):
            if ".." in self.path or "\\" in self.path or "%" in self.path:
                self.send_error(404)
                return
            super().send_trace_webpage()

        def start_websocket(self):
            # the stock handshake (can_remote 0.3), with QuietProtocol
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol",
                                                           "can.json.v1").split(",")]
            name = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", name)
            self.end_headers()
            protocol = QuietProtocol(self.server.config, WebSocket(None, name, sock=self.request))
            self.server.clients.append(protocol)
            try:
                protocol.run()
            finally:
                self.server.clients.remove(protocol)

    class Server(RemoteServer):
        allow_reuse_address = True

    server = Server(host, port, **bus_config)
    server.RequestHandlerClass = SafeHandler
    return server


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecu-emulator``; returns the exit code (see the module docstring)."""
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
    except SystemExit as exc:   # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    logging.basicConfig(level=getattr(logging, ns.log_level.upper()),
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return _run(ns)
    except UsageError as exc:
        print(f"ecu-emulator: error: {exc} (see --help)", file=sys.stderr)
        return EXIT_USAGE
    except BusOpenError as exc:
        print(f"ecu-emulator: error: {exc}", file=sys.stderr)
        return EXIT_BUS
    except Exception as exc:  # noqa: BLE001 - one clear message, traceback only when debugging
        log.debug("runtime error", exc_info=True)
        print(f"ecu-emulator: runtime error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME


def _run(ns: argparse.Namespace) -> int:
    config = check_options(ns)
    from .can_node import CanNode, DbcContract
    from .ecu import Ecu, warm_up

    try:
        contract = DbcContract(ns.dbc)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    ecu = Ecu(seed=ns.seed)
    log.info("warm-up %.2f s", warm_up(ecu.config))

    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("%s received, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        bus = can.cli.create_bus_from_namespace(ns)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ or exc
        raise BusOpenError(f"cannot open CAN bus {config.get('interface')}:{config.get('channel')}:"
                           f" {type(cause).__name__}: {cause}") from None
    server = server_thread = None
    try:
        log.info("ECU on %s (%d cylinders), %s", bus.channel_info, ecu.n_cylinders,
                 "as fast as possible" if ns.fast else f"speed x{ns.speed:g}")
        if ns.serve_remote is not None:
            host, port = parse_host_port(ns.serve_remote)
            channel = getattr(bus, "channel_id", config.get("channel"))
            try:
                server = _remote_server(host, port, {"interface": "virtual", "channel": channel})
            except OSError as exc:
                raise BusOpenError(f"cannot serve on {host}:{port}: {exc}") from None
            server_thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                                             name="remote-server", daemon=True)
            server_thread.start()
            url = f"ws://{host}:{server.server_port}/"
            log.info("serving the bus at %s (python-can interface 'remote')", url)
            print(f"ecu-emulator: serving {url}", flush=True)
        node = CanNode(ecu, bus, contract=contract, send_true_energy=not ns.no_true_energy)
        wall0 = time.monotonic()
        stats = node.run(stop, speed=None if ns.fast else ns.speed, max_cycles=ns.cycles,
                         max_duration_s=ns.duration)
        wall = time.monotonic() - wall0
        log.info("stopped after %d cycles in %.1f s (%.0f cycles/s, emulated %.1f s); frames tx %d "
                 "rx %d, rejected %s, overruns %d", stats.cycles, wall,
                 stats.cycles / wall if wall > 0 else 0.0, node.emulated_time_s, stats.frames_tx,
                 stats.frames_rx, stats.rejected_total, stats.overruns)
        return EXIT_OK
    finally:
        if server is not None:
            server.shutdown()
            for client in list(server.clients):
                try:
                    client.close()
                except OSError:
                    pass
            server.server_close()
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == "__main__":
    sys.exit(main())
