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
``--allow-non-loopback`` (the rules are ``bench_tool.transport``'s, shared
with the bench tool). (python-can binds its multicast socket on all
interfaces; with ``hop_limit=0`` nothing is sent off the host.)

No one in but the remote server's own clients: a WebSocket upgrade whose
``Origin`` is present and not ``http://127.0.0.1:PORT`` or
``http://localhost:PORT`` is refused (403; a web page in a browser on this
PC can open ``ws://127.0.0.1:PORT/`` from any site), and with
``--serve-remote-token-file FILE`` (readable by its owner only) or
``--serve-remote-token TOKEN`` one that does not present the token is
refused (401). A client presents it as ``?token=TOKEN``, as a header
``Authorization: Bearer TOKEN`` or ``X-Can-Token: TOKEN``, or as the path
``/token/TOKEN`` (python-can-remote's own client sends only its URL's path)::

    ecu-emulator -i virtual -c ecu --serve-remote --serve-remote-token-file ~/.cng-token
    can.Bus(interface="remote", channel="ws://127.0.0.1:54701/token/SECRET")
    bench-tool monitor -i remote -c "ws://127.0.0.1:54701/?token=SECRET"

The trace web page is off unless ``--serve-remote-web`` (it refuses paths
with ``..``: python-can-remote 0.3 would serve any file the process can
read). Each remote client gets its own virtual bus on the emulator's
channel; the client cannot choose another interface or channel.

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
import logging
import signal
import sys
import threading
import time

import can
import can.cli

from bench_tool.transport import (TransportPolicyError, check_loopback_bus, is_loopback,
                                  read_token_file, token_matches, token_of_request)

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
    parser.add_argument("--serve-remote-token", metavar="TOKEN",
                        help="shared secret remote clients must present (URL ?token=, path "
                             "/token/TOKEN, or header Authorization: Bearer); visible in the "
                             "process list, prefer --serve-remote-token-file")
    parser.add_argument("--serve-remote-token-file", metavar="PATH",
                        help="read the shared secret from PATH (readable by its owner only)")
    parser.add_argument("--serve-remote-web", action="store_true",
                        help="also serve python-can-remote's trace web page (off by default)")
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="allow --serve-remote on a non-loopback address and udp_multicast "
                             "with hop_limit > 0")
    parser.add_argument("--seed", type=int, default=0, help="seed of the emulated plant (default 0)")
    from .controller.strategies import DEFAULT_STRATEGY, STRATEGIES
    parser.add_argument("--strategy", choices=sorted(STRATEGIES), default=DEFAULT_STRATEGY,
                        help="search strategy of the eight brake-pulse optimisers "
                             "(default %(default)s)")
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
    try:
        check_loopback_bus(config, ns.allow_non_loopback)
    except TransportPolicyError as exc:
        raise UsageError(str(exc)) from None
    if ns.serve_remote_token is not None and ns.serve_remote_token_file is not None:
        raise UsageError("give --serve-remote-token or --serve-remote-token-file, not both")
    if ns.serve_remote is None and (ns.serve_remote_token or ns.serve_remote_token_file
                                    or ns.serve_remote_web):
        raise UsageError("--serve-remote-token/-token-file/-web need --serve-remote")
    if ns.serve_remote is not None:
        if interface != "virtual":
            raise UsageError("--serve-remote serves the emulator's virtual bus: use --interface virtual")
        host, _ = parse_host_port(ns.serve_remote)
        if not is_loopback(host) and not ns.allow_non_loopback:
            raise UsageError(f"--serve-remote {host} is not a loopback address; "
                             "add --allow-non-loopback to expose the bus to the network")
    return config


def _remote_server(host: str, port: int, bus_config: dict, token: str | None = None,
                   web: bool = False):
    """A python-can-remote server on (host, port) that opens ``bus_config`` per client.

    No one in but its own clients: a WebSocket upgrade is refused (403) when
    its ``Origin`` is present and not a loopback origin of this server's port
    (a web page in a browser on this PC, which may open ``ws://127.0.0.1``
    from any site, always sends its own origin), and (401) when ``token`` is
    set and the request does not present it (forms: ``bench_tool.transport``).
    The trace web page is served only with ``web``; the stock handler joins
    the raw request path to its package folder, which lets ``..`` escape it,
    so such paths are refused.
    """
    from can_remote.server import ClientRequestHandler, RemoteServer, RemoteServerProtocol
    from can_remote.websocket import WebSocket, get_accept_key

    class QuietProtocol(RemoteServerProtocol):
        """A client that vanishes (killed, unplugged) is one log line, not a
        traceback from the stock protocol's sending thread."""

        def _send_to_client(self):
            try:
                super()._send_to_client()
            except OSError as exc:
                log.info("remote client gone (%s)", exc)
                self.running = False
                self.bus.shutdown()

    class GuardedHandler(ClientRequestHandler):
        def do_GET(self):
            if self.headers.get("Upgrade", "").lower() != "websocket":
                self._web_page()
                return
            refusal = self._refusal()
            if refusal is not None:
                code, why = refusal
                log.warning("remote server: refused WebSocket upgrade from %s: %s",
                            self.address_string(), why)
                self.send_error(code, why)
                return
            try:
                self.start_websocket()
            except OSError as exc:    # the client vanished while we closed it
                log.info("remote client %s gone (%s)", self.address_string(), exc)

        def start_websocket(self):
            """The stock upgrade (python-can-remote 0.3) with :class:`QuietProtocol`."""
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
            protocol = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", protocol)
            self.end_headers()
            client = QuietProtocol(self.server.config, WebSocket(None, protocol, sock=self.request))
            self.server.clients.append(client)
            try:
                client.run()
            finally:
                self.server.clients.remove(client)

        def _refusal(self) -> tuple[int, str] | None:
            origin = self.headers.get("Origin")
            own = {f"http://{name}:{self.server.server_port}" for name in ("127.0.0.1", "localhost")}
            if origin is not None and origin.rstrip("/").lower() not in own:
                return 403, "foreign Origin"
            if self.server.token is not None and not token_matches(
                    token_of_request(self.path, self.headers), self.server.token):
                return 401, "missing or wrong token"
            return None

        def _web_page(self):
            if not self.server.web:
                self.send_error(404, "trace web page off (ecu-emulator --serve-remote-web)")
                return
            if ".." in self.path or "\\" in self.path or "%" in self.path:
                self.send_error(404)
                return
            self.send_trace_webpage()


    class Server(RemoteServer):
        allow_reuse_address = True

    server = Server(host, port, **bus_config)
    server.RequestHandlerClass = GuardedHandler
    server.token = token
    server.web = web
    return server


def _server_token(ns: argparse.Namespace) -> str | None:
    """The remote server's shared secret from the options (UsageError if unusable)."""
    if ns.serve_remote_token_file is not None:
        try:
            return read_token_file(ns.serve_remote_token_file)
        except TransportPolicyError as exc:
            raise UsageError(str(exc)) from None
    if ns.serve_remote_token is not None and not ns.serve_remote_token.strip():
        raise UsageError("--serve-remote-token is empty")
    return ns.serve_remote_token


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
    ecu = Ecu(seed=ns.seed, strategy=ns.strategy)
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
                server = _remote_server(host, port, {"interface": "virtual", "channel": channel},
                                        token=_server_token(ns), web=ns.serve_remote_web)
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
