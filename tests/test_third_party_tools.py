"""The emulator's frames decode in tools that no one here wrote: python-can's
``can.logger`` records them from the emulator process over python-can-remote,
and ``cantools decode`` decodes that log through the project's DBC."""

import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_can_logger_and_cantools_decode_read_the_emulator(tmp_path):
    emu = subprocess.Popen(
        [sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual", "--channel",
         f"tp-{uuid.uuid4().hex[:8]}", "--serve-remote", "127.0.0.1:0", "--fast", "--duration", "30",
         "--log-level", "error"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = re.search(r"(ws://127\.0\.0\.1:\d+/)", emu.stdout.readline()).group(1)
        log = tmp_path / "emulator.log"
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "remote", "-c", url,
                                   "-f", str(log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 20_000):
            time.sleep(0.2)
        logger.send_signal(signal.SIGINT)
        logger.wait(timeout=10)
    finally:
        emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=10)
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(REPO / "dbc" / "cng_injector.dbc")], stdin=log.open(),
                             capture_output=True, text=True, timeout=60)
    assert decoded.returncode == 0, decoded.stderr
    lines = decoded.stdout.splitlines()
    assert len(lines) > 100
    for name in ("ECU_PulsePattern", "ECU_Energy", "ECU_EnergyTrue", "ECU_OptimiserState", "ECU_Status"):
        assert any(f":: {name}(" in line for line in lines), name
    assert not any("Unknown frame id" in line for line in lines)


def _tmux_screen(command: list[str], wait_s: float, needle: str) -> str:
    """Run a curses tool in a detached tmux pane and return its screen once ``needle`` shows."""
    session = f"t{uuid.uuid4().hex[:8]}"
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "160", "-y", "50",
                    " ".join(command)], check=True)
    try:
        deadline = time.monotonic() + wait_s
        screen = ""
        while time.monotonic() < deadline:
            time.sleep(0.5)
            screen = subprocess.run(["tmux", "capture-pane", "-p", "-t", session],
                                    capture_output=True, text=True).stdout
            if needle in screen:
                break
        return screen
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)


def test_cantools_monitor_and_can_viewer_show_the_emulator():
    """The curses tools on a terminal (tmux), against the emulator process."""
    emu = subprocess.Popen(
        [sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual", "--channel",
         f"tv-{uuid.uuid4().hex[:8]}", "--serve-remote", "127.0.0.1:0", "--speed", "1",
         "--duration", "60", "--log-level", "error"], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        url = re.search(r"(ws://127\.0\.0\.1:\d+/)", emu.stdout.readline()).group(1)
        monitor = _tmux_screen([sys.executable, "-m", "cantools", "monitor", "-i", "remote", "-c", url,
                                str(REPO / "dbc" / "cng_injector.dbc")], 20, "ECU_Energy(")
        viewer = _tmux_screen([sys.executable, "-m", "can.viewer", "-i", "remote", "-c", url], 20,
                              "0x213")
    finally:
        emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=10)
    # cantools lists the decoded messages by name; the first screen holds these
    assert "ECU_CoilTemp(" in monitor and "ECU_Energy(" in monitor and "W_open:" in monitor
    assert "Errors: 0" in monitor
    for frame_id in ("0x200", "0x210", "0x211", "0x212", "0x213"):
        assert frame_id in viewer
