"""Every command of README.md's fenced command blocks runs, as written.

The test parses README.md, keeps the fenced blocks whose lines are commands
(``.venv/bin/...``, ``scripts/...``, ``python ...``; ``#`` comments and text
after `` # `` dropped, ``a ; b`` split into its commands) and runs each
block, one test per block, in a scratch copy of the repository (every
top-level entry symlinked, so outputs such as ``run.blf`` or ``results/`` land
in the scratch directory; ``../shared`` is linked beside it). A command fails
the test on a non-zero exit, on ``Traceback`` in its output, or when it does
not end in time.

How a command runs is decided by its family, :data:`FAMILIES` (first match
wins; a command that matches none fails the test, so a new kind of command
gets an entry rather than being skipped silently):

- the emulator serving a bus (``ecu-emulator ... --serve-remote`` or
  ``-i udp_multicast``) is started in the background before the other
  commands of its block and stopped (SIGTERM, exit 0 expected) after them;
  a block whose commands talk to an emulator but has none of its own (the
  third-party tools: "with the emulator above") gets the README's first
  emulator of that transport;
- dashboards and curses tools (``bench-tool monitor``/``interactive``,
  ``cantools monitor``, ``can.viewer``) run on a pseudo-terminal, as a user
  types them, until their screen shows what they are for, then get the key
  (``q``) or signal (SIGINT, the user's Ctrl-C) that ends them;
- ``can.logger`` runs until its log file has frames, then SIGINT;
- ``scripts/test`` is not run: it runs this suite (it would recurse). Every
  other command runs to its end, ``scripts/demo`` included (the project's
  main job; its set-up finds the installed ``.venv``).

The one change to a command as written: the documented addresses
(``ws://127.0.0.1:54701/``, the multicast group's default port) are replaced
by free ones, so that the test runs beside other runs on this host; the
emulator's ``--serve-remote`` then binds 127.0.0.1 on a free port.

Without a terminal ``bench-tool monitor`` prints one plain-text snapshot when
it ends (``--duration``); on a terminal it is a live view. Both are the
same model; this test runs the terminal case, the way the README shows it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import pty
import re
import select
import shlex
import signal
import struct
import subprocess
import termios
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest
from procs import end_group, popen_group
from waiting import PipeReader

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"

DOC_URL = "ws://127.0.0.1:54701/"
DOC_GROUP = "239.74.163.2"
ONE_SHOT_TIMEOUT_S = 600.0      # generous: the identify commands take ~30 s on an idle host
READY_TIMEOUT_S = 120.0         # a dashboard must show its data within this
EXIT_TIMEOUT_S = 30.0
_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[()][A-Z0-9]|\x1b[=>]|\x1b\][^\x07]*\x07")


# ------------------------------------------------------------------------ parsing

@dataclass(frozen=True)
class Block:
    """One fenced block of README.md: its first line number and its commands."""

    line: int
    commands: tuple[str, ...]


def _is_command(text: str) -> bool:
    return bool(re.match(r"(\.venv/bin/|scripts/|python3? )", text))


def command_blocks(text: str) -> list[Block]:
    """The fenced blocks of ``text`` whose every non-comment line is a command."""
    blocks, inside, start, lines = [], False, 0, []
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            if inside:
                commands = _commands(lines)
                if commands:
                    blocks.append(Block(start, tuple(commands)))
            inside, start, lines = not inside, number + 1, []
        elif inside:
            lines.append(line)
    return blocks


def _commands(lines: list[str]) -> list[str] | None:
    commands = []
    for line in lines:
        line = line.split(" # ", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        if not _is_command(line):
            return None                 # not a command block (code, a table, ...)
        commands += [part.strip() for part in line.split(" ; ")]
    return commands or None


# ----------------------------------------------------------------------- families

@dataclass(frozen=True)
class Family:
    """How to run the commands that match ``pattern`` (a regular expression)."""

    name: str
    pattern: str
    kind: str                   #: "server", "terminal", "logger", "one_shot" or "not_run"
    ready: str = ""             #: terminal: regular expression on the screen that shows it works
    stop: str = ""              #: terminal: "SIGINT" or the key that ends it
    why: str = ""               #: not_run: the reason


#: the bench's status line once an ECU_Status arrived (the table frame shows before any data)
_ECU_SHOWN = r"ECU (init|running|degraded|safe_state)\s+mode "

FAMILIES: tuple[Family, ...] = (
    Family("the test suite", r"^scripts/test\b", "not_run",
           why="runs this suite, which would recurse"),
    Family("emulator serving a bus", r"\becu-emulator\b.*(--serve-remote|udp_multicast)", "server"),
    Family("bench dashboard", r"\bbench-tool monitor\b", "terminal", ready=_ECU_SHOWN, stop="SIGINT"),
    Family("bench interactive", r"\bbench-tool interactive\b", "terminal", ready=_ECU_SHOWN, stop="q"),
    Family("cantools monitor", r"-m cantools monitor\b", "terminal", ready=r"ECU_Energy\(", stop="q"),
    Family("can.viewer", r"-m can\.viewer\b", "terminal", ready=r"0x213", stop="q"),
    Family("can.logger", r"-m can\.logger\b", "logger"),
    Family("anything else: runs to its end", r".", "one_shot"),
)


def family(command: str) -> Family:
    """The first family whose pattern matches ``command``."""
    for fam in FAMILIES:
        if re.search(fam.pattern, command):
            return fam
    raise AssertionError(f"no family for {command!r}")   # unreachable: the last matches all


def transport(command: str) -> str | None:
    """The emulator a command needs: "remote", "udp_multicast" or None."""
    if DOC_URL in command or "--serve-remote" in command:
        return "remote"
    if DOC_GROUP in command:
        return "udp_multicast"
    return None


# ---------------------------------------------------------------------- processes

@dataclass
class Rig:
    """The scratch copy of the repository, the environment, and the live addresses."""

    cwd: Path
    env: dict[str, str]
    url: str = ""
    udp_port: int = 0

    def localise(self, command: str) -> str:
        """``command`` with the documented addresses replaced by this run's."""
        if "--serve-remote" in command and not re.search(r"--serve-remote\s+\S+:\d+", command):
            command = command.replace("--serve-remote", "--serve-remote 127.0.0.1:0")
        if self.url:
            command = command.replace(DOC_URL, self.url)
        if self.udp_port and DOC_GROUP in command:
            command = command.replace("--bus-kwargs", f"--bus-kwargs port={self.udp_port}")
        return command


def _scratch(tmp_path: Path) -> Path:
    """A directory that looks like the repository (symlinks) with ../shared beside it."""
    cwd = tmp_path / "repo"
    cwd.mkdir()
    for entry in REPO.iterdir():
        if entry.name not in ("results", ".git", ".pytest_cache"):
            (cwd / entry.name).symlink_to(entry)
    shared = REPO.parent / "shared"
    if shared.exists():
        (tmp_path / "shared").symlink_to(shared)
    return cwd


def _failure(command: str, what: str, output: str) -> str:
    return f"README command failed: {command}\n{what}\n--- output ---\n{output[-6000:]}"


def _check_output(command: str, rc: int | None, output: str) -> None:
    if "Traceback" in output:
        pytest.fail(_failure(command, f"a traceback (exit code {rc})",
                             output[output.index("Traceback"):][:6000]), pytrace=False)
    if rc != 0:
        pytest.fail(_failure(command, f"exit code {rc}", output), pytrace=False)


def run_one_shot(rig: Rig, command: str) -> None:
    proc = popen_group(["bash", "-c", rig.localise(command)], cwd=rig.cwd, env=rig.env,
                       stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    try:
        out = proc.communicate(timeout=ONE_SHOT_TIMEOUT_S)[0]
    except subprocess.TimeoutExpired:
        end_group(proc, signal.SIGKILL)
        raise AssertionError(_failure(command, f"still running after {ONE_SHOT_TIMEOUT_S:g} s",
                                      proc.communicate()[0])) from None
    finally:
        # also on pytest-timeout's exception: whatever the command started in the
        # background (an emulator) goes with it
        end_group(proc, signal.SIGKILL)
    _check_output(command, proc.returncode, out)


class Server:
    """A background emulator; :meth:`stop` ends it with SIGTERM and checks it,
    :meth:`kill` ends its process group on any other path."""

    def __init__(self, rig: Rig, command: str):
        self.command = command
        kind = transport(command)
        if kind == "udp_multicast" and not rig.udp_port:
            rig.udp_port = 40000 + uuid.uuid4().int % 20000
        self.proc = popen_group(["bash", "-c", "exec " + rig.localise(command)], cwd=rig.cwd,
                                env=rig.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        assert self.proc.stdout is not None
        self._out = PipeReader(self.proc.stdout, command)
        try:
            # running: "ECU on <bus>" is logged once the bus is open and SIGTERM is handled
            self._out.wait_for(r"ECU on ", READY_TIMEOUT_S)
            if kind == "remote":
                rig.url = self._out.wait_for(r"(ws://127\.0\.0\.1:\d+/)", READY_TIMEOUT_S).group(1)
        except AssertionError:
            self.kill()
            raise AssertionError(_failure(self.command, f"did not start (exit code "
                                          f"{self.proc.returncode})", self.text())) from None
        except BaseException:           # pytest-timeout's exception: never leave it running
            self.kill()
            raise

    def text(self) -> str:
        return self._out.text(timeout_s=0 if self.proc.poll() is None else EXIT_TIMEOUT_S)

    def stop(self) -> None:
        rc = end_group(self.proc, signal.SIGTERM, timeout_s=EXIT_TIMEOUT_S)
        _check_output(self.command, rc, self.text())

    def kill(self) -> None:
        end_group(self.proc, signal.SIGKILL)


def run_terminal(rig: Rig, command: str, fam: Family) -> None:
    """Run ``command`` on a pseudo-terminal until ``fam.ready`` shows, then stop it."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 170, 0, 0))
    env = {**rig.env, "TERM": "xterm-256color", "COLUMNS": "170", "LINES": "50"}
    proc = popen_group(["bash", "-c", "exec " + rig.localise(command)], cwd=rig.cwd, env=env,
                       stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    screen = bytearray()

    def read(timeout_s: float) -> None:
        if select.select([master], [], [], timeout_s)[0]:
            try:
                screen.extend(os.read(master, 65536))
            except OSError:        # EIO: the process has closed the terminal
                time.sleep(timeout_s)

    def text() -> str:
        return _ANSI.sub("", screen.decode(errors="replace"))

    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not re.search(fam.ready, text()) and proc.poll() is None and time.monotonic() < deadline:
            read(0.2)
        if not re.search(fam.ready, text()):
            if proc.poll() is not None:        # ended by itself: say how
                _check_output(command, proc.returncode, text())
            end_group(proc, signal.SIGKILL)
            raise AssertionError(_failure(command, f"never showed {fam.ready!r} (exit code "
                                          f"{proc.returncode})", text()))
        if fam.stop == "SIGINT":
            proc.send_signal(signal.SIGINT)
        else:
            os.write(master, fam.stop.encode())
        deadline = time.monotonic() + EXIT_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline:
            read(0.2)
        if proc.poll() is None:
            end_group(proc, signal.SIGKILL)
            raise AssertionError(_failure(command, f"did not end after {fam.stop}", text()))
        read(0.1)
    finally:
        end_group(proc, signal.SIGKILL)     # on every path, also when it ended by itself
        os.close(master)
    _check_output(command, proc.returncode, text())


def run_logger(rig: Rig, command: str) -> None:
    """Run a logger until its ``-f`` file holds frames, then SIGINT (Ctrl-C)."""
    args = shlex.split(command)
    log = rig.cwd / args[args.index("-f") + 1]
    proc = popen_group(["bash", "-c", "exec " + rig.localise(command)], cwd=rig.cwd,
                       env=rig.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline and \
                (not log.exists() or log.stat().st_size < 20_000):
            time.sleep(0.2)    # a file growing: there is nothing to wait on but its size
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            end_group(proc, signal.SIGKILL)
            out, _ = proc.communicate()
    finally:
        end_group(proc, signal.SIGKILL)
    _check_output(command, proc.returncode, out)
    assert log.exists() and log.stat().st_size >= 20_000, _failure(command, "logged too little", out)


def _require_installed_venv(command: str) -> None:
    """A ``scripts/`` command sources scripts/_venv.sh, which reinstalls the project
    (from the scratch copy: wrong) when pyproject.toml changed since .venv was set up."""
    digest = hashlib.sha1((REPO / "pyproject.toml").read_bytes()).hexdigest()[:12]
    assert (REPO / ".venv" / f".installed-{digest}").exists(), (
        f"{command}: .venv is not installed for this pyproject.toml; run scripts/test "
        "(it reinstalls) before this test")


# -------------------------------------------------------------------------- tests

BLOCKS = command_blocks(README.read_text(encoding="utf-8"))


def _first_server(kind: str) -> str:
    """The README's first emulator command of transport ``kind``."""
    for block in BLOCKS:
        for command in block.commands:
            if family(command).kind == "server" and transport(command) == kind:
                return command
    raise AssertionError(f"README.md documents no emulator for {kind}")


def test_readme_has_command_blocks_and_every_command_has_a_family():
    assert len(BLOCKS) >= 4
    commands = [c for b in BLOCKS for c in b.commands]
    assert any("bench-tool monitor" in c for c in commands)
    assert sum(family(c).kind == "not_run" for c in commands) <= 1   # scripts/test only
    # the parser keeps the text as written (no block is silently dropped)
    assert command_blocks("```\n.venv/bin/x a ; .venv/bin/y # note\n# c\n```\n```\nint a;\n```") == \
        [Block(2, (".venv/bin/x a", ".venv/bin/y"))]


def _block_id(block: Block) -> str:
    first = re.sub(r"^(\.venv/bin/)?(python3? -m )?", "", block.commands[0])
    return f"README.md:{block.line}:" + "-".join(first.split()[:2])


@pytest.mark.slow
@pytest.mark.parametrize("block", BLOCKS, ids=[_block_id(b) for b in BLOCKS])
def test_readme_command_block_runs_as_written(block, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(NUMBA_NUM_THREADS=env.get("NUMBA_NUM_THREADS", "1"), PYTHONUNBUFFERED="1")
    rig = Rig(_scratch(tmp_path), env)
    servers: list[Server] = []
    try:
        needs = {transport(c) for c in block.commands} - {None}
        own = {transport(c) for c in block.commands if family(c).kind == "server"}
        for kind in sorted(needs - own):          # "with the emulator above"
            servers.append(Server(rig, _first_server(kind)))
        for command in block.commands:            # the block's own emulators first
            if family(command).kind == "server":
                servers.append(Server(rig, command))
        for command in block.commands:
            fam = family(command)
            if fam.kind in ("not_run", "server"):
                continue
            if command.startswith("scripts/"):
                _require_installed_venv(command)
            if fam.kind == "terminal":
                run_terminal(rig, command, fam)
            elif fam.kind == "logger":
                run_logger(rig, command)
            else:
                run_one_shot(rig, command)
        for server in servers:
            server.stop()
    finally:
        for server in servers:
            server.kill()
