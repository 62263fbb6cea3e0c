"""The emulator's frames decode in tools that no one here wrote: python-can's
``can.logger`` records them from the emulator process over python-can-remote,
and ``cantools decode`` decodes that log through the project's DBC."""

import os
import signal
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

from procs import end_group, popen_group
from waiting import PipeReader, wait_until

REPO = Path(__file__).resolve().parents[1]
URL = r"(ws://127\.0\.0\.1:\d+/)"     # "ecu-emulator: serving ws://127.0.0.1:PORT/"


def test_can_logger_and_cantools_decode_read_the_emulator(tmp_path):
    emu = popen_group(
        [sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual", "--channel",
         f"tp-{uuid.uuid4().hex[:8]}", "--serve-remote", "127.0.0.1:0", "--fast", "--duration", "120",
         "--log-level", "error"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        text=True)
    try:
        url = PipeReader(emu.stdout, "emulator stdout").wait_for(URL, 60).group(1)
        log = tmp_path / "emulator.log"
        logger = popen_group([sys.executable, "-m", "can.logger", "-i", "remote", "-c", url,
                              "-f", str(log)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        try:
            wait_until(lambda: log.exists() and log.stat().st_size >= 20_000, 60,
                       "can.logger to write 20 kB", interval_s=0.2)
        finally:
            # generous: it writes its file on the way out
            end_group(logger, signal.SIGINT, timeout_s=120)
    finally:
        end_group(emu, signal.SIGTERM, timeout_s=30)
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(REPO / "dbc" / "cng_injector.dbc")], stdin=log.open(),
                             capture_output=True, text=True, timeout=60)
    assert decoded.returncode == 0, decoded.stderr
    lines = decoded.stdout.splitlines()
    assert len(lines) > 100
    for name in ("ECU_PulsePattern", "ECU_Energy", "ECU_EnergyTrue", "ECU_OptimiserState", "ECU_Status"):
        assert any(f":: {name}(" in line for line in lines), name
    assert not any("Unknown frame id" in line for line in lines)


def _tmux_screen(command: list[str], needles: tuple[str, ...], timeout_s: float = 60) -> str:
    """Run a curses tool in a detached tmux pane and return its screen once it shows
    every one of ``needles`` (the tools fill their screens over several refreshes).

    Each call has a tmux server of its own (``-S``, a socket in a temporary directory): on a shared server, killing
    the last session makes the server exit, and a ``new-session`` arriving
    meanwhile (the next call, or anyone else's tmux) fails with "server exited
    unexpectedly" (seen once in a full run)."""
    session = f"t{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="tmux-") as sockets:
        tmux = ["tmux", "-S", os.path.join(sockets, "server")]
        subprocess.run([*tmux, "new-session", "-d", "-s", session, "-x", "160", "-y", "50",
                        " ".join(command)], check=True, timeout=30)
        try:
            return _screen_showing(tmux, session, needles, timeout_s)
        finally:
            subprocess.run([*tmux, "kill-server"], capture_output=True, timeout=30)


def _screen_showing(tmux: list[str], session: str, needles: tuple[str, ...], timeout_s: float) -> str:
    def screen_if_complete():
        screen = subprocess.run([*tmux, "capture-pane", "-p", "-t", session],
                                capture_output=True, text=True, timeout=30).stdout
        return screen if all(n in screen for n in needles) else ""
    return wait_until(screen_if_complete, timeout_s, f"a screen showing {needles}", interval_s=0.5)


def test_cantools_monitor_and_can_viewer_show_the_emulator():
    """The curses tools on a terminal (tmux), against the emulator process."""
    emu = popen_group(
        [sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual", "--channel",
         f"tv-{uuid.uuid4().hex[:8]}", "--serve-remote", "127.0.0.1:0", "--speed", "1",
         "--duration", "180", "--log-level", "error"], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL, text=True)
    try:
        url = PipeReader(emu.stdout, "emulator stdout").wait_for(URL, 60).group(1)
        # cantools lists the decoded messages by name, can.viewer the frame ids
        monitor = _tmux_screen([sys.executable, "-m", "cantools", "monitor", "-i", "remote", "-c", url,
                                str(REPO / "dbc" / "cng_injector.dbc")],
                               ("ECU_CoilTemp(", "ECU_Energy(", "W_open:"))
        viewer = _tmux_screen([sys.executable, "-m", "can.viewer", "-i", "remote", "-c", url],
                              ("0x200", "0x210", "0x211", "0x212", "0x213"))
    finally:
        end_group(emu, signal.SIGTERM, timeout_s=30)
    assert "Errors: 0" in monitor
    assert all(f in viewer for f in ("0x200", "0x210", "0x211", "0x212", "0x213"))
