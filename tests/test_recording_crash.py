"""Crash-safe recording: ``bench-tool record`` killed with SIGKILL (a power
cut, an OOM kill) against a running emulator leaves a file that ``bench-tool
decode`` reads up to its last complete frame; truncated files of every format
decode with one warning; an unwritable path or a full disk is one message and
a non-zero exit."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from bench_tool.recording import RecordingError, journal_path, read_recording, record
from procs import REPO, Emulator, bench_tool

FORMATS = [".asc", ".blf", ".csv", ".log", ".trc"]
if importlib.util.find_spec("asammdf") is not None:
    FORMATS.append(".mf4")


class Listener:
    """A second, independent remote client that notes every frame's timestamp."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.stamps: list[float] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                self.stamps.append(msg.timestamp)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()


def decode_cli(path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench_tool.cli", "decode", "--json", str(path)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("suffix", [".blf", ".log"])  # formats with absolute time stamps
def test_sigkill_of_the_recorder_loses_at_most_the_last_second(tmp_path, suffix):
    emu = Emulator(transport="remote")
    listener = Listener(emu.bus())
    path = tmp_path / f"run{suffix}"
    rec = bench_tool("record", str(path), *emu.bus_args())
    try:
        rec.wait_line("recording to")
        deadline = time.monotonic() + 4.0       # the scenario: killed after 4 s of recording
        while time.monotonic() < deadline:
            assert rec.proc.poll() is None, rec.stderr_text()
            time.sleep(0.1)
        t_kill = time.time()
        rec.stop(signal.SIGKILL)
    finally:
        listener.close()
        emu.stop()
    result = decode_cli(path)
    assert result.returncode == 0, result.stderr
    stamps = [float(line.split('"t": ')[1].split(",")[0]) for line in result.stdout.splitlines()]
    assert stamps, result.stderr
    # the listener heard the same frames (the emulator's bus stamps them): all
    # of them from the recorder's first frame to 1 s before the kill are in the file
    window = [t for t in listener.stamps if stamps[0] <= t <= t_kill - 1.0]
    in_file = [t for t in stamps if t <= t_kill - 1.0]
    assert len(window) > 100, "the emulator sent too little to mean anything"
    assert len(in_file) >= len(window)


def make_recording(path, n: int = 200) -> list[can.Message]:
    """``n`` frames recorded through the crash-safe writer (closed properly)."""
    ch = f"crash-{os.getpid()}-{path.name}"
    frames = [can.Message(arbitration_id=0x100 + i % 7, data=bytes([i % 256] * 8),
                          is_extended_id=False, timestamp=1_700_000_000.0 + i * 0.001) for i in range(n)]
    with can.Bus(interface="virtual", channel=ch) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        result = {}
        t = threading.Thread(target=lambda: result.update(s=record(rx, path, max_frames=n)))
        t.start()
        for f in frames:
            tx.send(f)
        t.join(timeout=120)     # generous (load): an MF4 is built at close
    assert not t.is_alive(), "the recorder did not end"
    assert result["s"].frames == n
    return frames


def mid_line_cut(data: bytes) -> bytes:
    """Two thirds of ``data``, cut inside a line (or an object), as a crash would."""
    cut = len(data) * 2 // 3
    while data[cut - 1:cut] == b"\n":
        cut -= 1
    return data[:cut]


@pytest.mark.parametrize("suffix", FORMATS)
def test_a_truncated_file_decodes_to_its_last_complete_frame_with_one_warning(tmp_path, suffix):
    path = tmp_path / f"rec{suffix}"
    frames = make_recording(path)
    if suffix == ".mf4":
        # a killed MF4 recorder leaves its journal: cut that (the MF4 is only built at close)
        journal = journal_path(path)
        can_log = can.Logger(str(journal))
        for f in frames:
            can_log(f)
        can_log.stop()
        journal.write_bytes(mid_line_cut(journal.read_bytes()))
    else:
        path.write_bytes(mid_line_cut(path.read_bytes()))
    back = read_recording(path)
    assert back.end_note is not None and str(path) in back.end_note
    assert 0 < len(back.frames) < len(frames)
    # every frame read is a complete, correct frame of the original, in order
    assert [(m.arbitration_id, bytes(m.data)) for m in back.frames] == \
        [(m.arbitration_id, bytes(m.data)) for m in frames[:len(back.frames)]]
    result = decode_cli(path)
    assert result.returncode == 0
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, result.stderr
    assert len(result.stdout.splitlines()) == len(back.frames)


def test_an_unwritable_path_is_one_message_and_exit_2(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    (tmp_path / "plain").write_text("a file, not a folder")
    # root may write into a read-only folder; nobody can write below a plain file
    target = ro / "x.blf" if not os.access(ro, os.W_OK) else tmp_path / "plain" / "x.blf"
    try:
        result = subprocess.run([sys.executable, "-m", "bench_tool.cli", "record", str(target),
                                 "-i", "virtual", "-c", "unwritable", "--duration", "1"],
                                cwd=REPO, capture_output=True, text=True, timeout=60)
    finally:
        ro.chmod(0o700)
    assert result.returncode == 2
    assert "cannot write" in result.stdout and "Traceback" not in result.stdout + result.stderr


def test_a_full_disk_is_one_message_and_a_non_zero_exit(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    os.symlink("/dev/full", tmp_path / "full.blf")
    result = subprocess.run([sys.executable, "-m", "bench_tool.cli", "record", str(tmp_path / "full.blf"),
                             "-i", "virtual", "-c", f"full-{os.getpid()}", "--duration", "2"],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    # the console wraps long lines (a deep tmp path): compare the words
    assert "No space left on device" in " ".join(result.stdout.split())
    assert "Traceback" not in result.stdout + result.stderr
    # with frames arriving: one RecordingError, raised by the recording loop
    os.symlink("/dev/full", tmp_path / "full.log")
    ch = f"full-{os.getpid()}-lib"
    with can.Bus(interface="virtual", channel=ch) as tx, \
            can.Bus(interface="virtual", channel=ch) as rx:
        errors = []

        def run():
            try:
                record(rx, tmp_path / "full.log", duration_s=60)
            except RecordingError as exc:
                errors.append(str(exc))
        t = threading.Thread(target=run)
        t.start()
        while t.is_alive():
            tx.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
            t.join(timeout=0.01)
    assert len(errors) == 1 and "No space left on device" in errors[0], errors


@pytest.mark.parametrize("suffix", [".blf", ".csv"])
def test_a_slow_trickle_of_frames_reaches_the_file_without_closing_it(tmp_path, suffix):
    """At a few frames in all (far below BLF's 128 KiB container), the frames are
    readable while the recorder is still open: the sync timer wrote them."""
    from bench_tool.recording import RecordingListener
    path = tmp_path / f"slow{suffix}"
    listener = RecordingListener(path)
    try:
        for i in range(3):
            listener.on_message_received(can.Message(arbitration_id=0x200 + i, data=bytes([i] * 8),
                                                     is_extended_id=False))
        deadline = time.monotonic() + 30
        got: list = []
        while len(got) < 3 and time.monotonic() < deadline:
            try:
                got = read_recording(path).frames
            except RecordingError:
                got = []
            time.sleep(0.05)
        assert [m.arbitration_id for m in got] == [0x200, 0x201, 0x202]
    finally:
        listener.stop()
    assert read_recording(path).end_note is None


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is None, reason="asammdf not installed")
def test_mf4_recording_round_trip_and_its_journal_is_removed(tmp_path):
    path = tmp_path / "run.mf4"
    frames = make_recording(path, n=50)
    assert not journal_path(path).exists()
    back = read_recording(path)
    assert back.end_note is None
    assert [(m.arbitration_id, bytes(m.data)) for m in back.frames] == \
        [(m.arbitration_id, bytes(m.data)) for m in frames]
