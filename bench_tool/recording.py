"""Record, replay and decode CAN traffic in python-can's log formats.

The format follows the file suffix, exactly as python-can's own
``can.Logger``/``can.LogReader`` choose it: ``.asc``, ``.blf``, ``.csv``,
``.log``, ``.trc`` and ``.mf4`` (the last only where asammdf is installed).
Decoding goes through the DBC only (cantools), so a recording from a real
ECU decodes the same way.

Crash safety (a recorder killed by SIGKILL, an OOM kill or a power cut):

- Every frame received is in the file (written and ``fsync``-ed) at most
  :data:`SYNC_INTERVAL_S` after the last sync plus one receive time-out,
  well within 1 s, whatever the frame rate. python-can's BLF writer keeps up
  to 128 KiB of frames in memory before it writes a container; here the
  buffered container is written on every sync and the file header (size,
  object count) rewritten, so a killed BLF file is a valid BLF file up to its
  last sync. The text formats are flushed on the same timer.
- MF4 cannot be written incrementally by python-can (asammdf builds the file
  when it is saved), so an ``.mf4`` recording goes to an append-only journal
  next to it (``NAME.mf4.journal.log``, python-can's canutils format) that is
  turned into MF4 at close and then removed. Reading an ``.mf4`` whose journal
  is still there (the recorder never closed it) reads the journal.
- Reading a truncated file (killed in the middle of a write, disk full)
  returns every frame up to the last complete one and one note saying where
  the file ends (:attr:`Recording.end_note`).
- A write error (unwritable path, full disk) raises :class:`RecordingError`
  with one message; the frames synced before it stay readable.
"""

from __future__ import annotations

import importlib.util
import io
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import can
import cantools
from can.io.blf import BLFWriter
from can.io.player import MESSAGE_READERS

#: Suffixes this tool records and replays (python-can's writers and readers).
FORMATS = (".asc", ".blf", ".csv", ".log", ".trc", ".mf4")
#: Line-based formats: a partial last line is the mark of a truncated file.
TEXT_FORMATS = (".asc", ".csv", ".log", ".trc")
#: Longest time [s] between two syncs of the file while frames arrive.
SYNC_INTERVAL_S = 0.5
#: Receive time-out [s] of the recording loop (bounds the time to the next sync check).
RECV_TIMEOUT_S = 0.05
JOURNAL_SUFFIX = ".journal.log"

_BLF_OBJ_HEADER = struct.Struct("<4sHHLL")   # signature, header size, version, object size, type
_BLF_FILE_HEADER_SIZE = 144


class RecordingError(Exception):
    """A recording that cannot be written or read; the message says why."""


class RecordingWriteError(RecordingError):
    """Writing failed part-way (full disk, I/O error); what was synced before stays readable."""


def _mf4_channel(msg: can.Message) -> can.Message:
    """``msg`` with a channel MF4 can store: python-can's MF4 writer takes the
    trailing number of the channel name (``channel2int``) into a uint8
    BusChannel and raises OverflowError above 255 (a virtual channel named
    ``...-455``); such a channel is written as 0 (unknown)."""
    from can.util import channel2int
    number = channel2int(msg.channel)
    if number is not None and not 0 <= number <= 255:
        msg.channel = 0
    return msg


def journal_path(path: str | Path) -> Path:
    """The append-only journal an ``.mf4`` recording is written to until it is closed."""
    path = Path(path)
    return path.with_name(path.name + JOURNAL_SUFFIX)


def check_format(path: str | Path, for_writing: bool) -> Path:
    """The path, if its suffix is a supported log format (RecordingError otherwise)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise RecordingError(f"{path}: unsupported log format {suffix or '(no suffix)'!r}; "
                             f"use one of {', '.join(FORMATS)}")
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise RecordingError(f"{path}: .mf4 needs the asammdf package (pip install asammdf)")
    if not for_writing and not path.is_file() and not (suffix == ".mf4" and journal_path(path).is_file()):
        raise RecordingError(f"{path}: no such file")
    return path


@dataclass
class RecordStats:
    """What a recording run wrote."""

    path: Path
    frames: int
    duration_s: float


# ----------------------------------------------------------------------------- writing

class _SyncedBLFWriter(BLFWriter):
    """python-can's BLF writer whose buffered container can be written on demand."""

    def sync(self) -> None:
        while self._buffer_size > 0:
            self._flush()
        # a header with the size and object count so far: the file is a
        # complete BLF file up to here even if the process dies now
        end = self.file.tell()
        self.file.seek(0)
        self._write_header(end)
        self.file.seek(end)
        self.file.flush()


class CrashSafeWriter:
    """A python-can writer for ``path`` (format by suffix) that reaches the disk
    on every :meth:`sync`; see the module docstring.

    :param path: the recording to write (replaced if it exists).
    :raises RecordingError: the file cannot be created.
    """

    def __init__(self, path: str | Path):
        self.path = check_format(path, for_writing=True)
        self.suffix = self.path.suffix.lower()
        self.frames = 0
        self.frames_synced = 0
        try:
            if self.suffix == ".blf":
                self._writer = _SyncedBLFWriter(str(self.path))
            elif self.suffix == ".mf4":
                self.path.open("wb").close()   # fails now, not at close, on an unwritable path
                self._writer = can.Logger(str(journal_path(self.path)))
            else:
                self._writer = can.Logger(str(self.path))
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write: {exc.strerror or exc}") from None

    def write(self, msg: can.Message) -> None:
        """Add one frame (it reaches the disk at the next :meth:`sync`)."""
        _fit_channel(msg)
        try:
            self._writer.on_message_received(msg)
        except OSError as exc:   # a text writer's full buffer is written here
            raise RecordingWriteError(self._write_failed(exc)) from None
        self.frames += 1

    def sync(self) -> None:
        """Write what is buffered and ``fsync`` it. RecordingError on a write error."""
        try:
            if isinstance(self._writer, _SyncedBLFWriter):
                self._writer.sync()
            else:
                self._writer.file.flush()
            os.fsync(self._writer.file.fileno())
        except OSError as exc:
            raise RecordingWriteError(self._write_failed(exc)) from None
        self.frames_synced = self.frames

    def close(self) -> None:
        """Finish the file (MF4: build it from the journal). RecordingError on a write error."""
        try:
            self._writer.stop()
        except OSError as exc:
            raise RecordingWriteError(self._write_failed(exc)) from None
        if self.suffix == ".mf4":
            self._journal_to_mf4()

    def abort(self) -> None:
        """Close after a write error, keeping what reached the file."""
        try:
            self._writer.stop()
        except (OSError, ValueError):
            pass   # the same error again; what was synced is on disk

    def _write_failed(self, exc: OSError) -> str:
        return (f"{self.path}: write failed ({exc.strerror or exc}) after {self.frames} frames; "
                f"the {self.frames_synced} frames synced before stay readable")

    def _journal_to_mf4(self) -> None:
        journal = journal_path(self.path)
        from can.io.mf4 import MF4Writer
        try:
            with can.LogReader(str(journal)) as reader, MF4Writer(str(self.path)) as mf4:
                for msg in reader:
                    mf4.on_message_received(_mf4_channel(msg))
        except OSError as exc:
            raise RecordingWriteError(f"{self.path}: cannot write the MF4 file ({exc.strerror or exc}); "
                                 f"the frames are in {journal}") from None
        journal.unlink()


class RecordingListener(can.Listener):
    """A :class:`CrashSafeWriter` as a python-can listener (for a bus another
    reader owns, e.g. ``BenchClient.add_listener``), synced by its own timer
    thread every :data:`SYNC_INTERVAL_S`. A write error ends the recording;
    :attr:`error` then holds its message.
    """

    def __init__(self, path: str | Path):
        self.writer = CrashSafeWriter(path)
        self.error: str | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sync_loop, name="recording-sync", daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if self.error is None:
                self._guard(self.writer.write, msg)

    def _sync_loop(self) -> None:
        while not self._stop.wait(SYNC_INTERVAL_S):
            with self._lock:
                if self.error is None:
                    self._guard(self.writer.sync)

    def _guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except RecordingWriteError as exc:
            self.error = str(exc)
            self.writer.abort()

    def stop(self) -> None:
        """Close the file (RecordingError if the last write fails)."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._lock:
            if self.error is None:
                self.writer.close()


def record(bus: can.BusABC, path: str | Path, stop: threading.Event | None = None,
           duration_s: float | None = None, max_frames: int | None = None,
           on_frame: Callable[[int], None] | None = None) -> RecordStats:
    """Write every frame received on ``bus`` to ``path`` until ``stop`` is set,
    ``duration_s`` [s] has passed or ``max_frames`` were written.

    Frames reach the disk at least every :data:`SYNC_INTERVAL_S`; the writer
    is closed in every case (also on KeyboardInterrupt).

    :raises RecordingError: the file cannot be created or a write failed
        (the message says how many frames stay readable).
    """
    writer = CrashSafeWriter(path)
    stop = stop or threading.Event()
    t0 = last_sync = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if max_frames is not None and writer.frames >= max_frames:
                break
            if now - last_sync >= SYNC_INTERVAL_S:
                writer.sync()
                last_sync = now
            msg = bus.recv(timeout=RECV_TIMEOUT_S)
            if msg is None:
                continue
            writer.write(msg)
            if on_frame is not None:
                on_frame(writer.frames)
    except RecordingWriteError:
        writer.abort()
        raise
    except BaseException:
        _close_quietly(writer)
        raise
    writer.close()
    return RecordStats(writer.path, writer.frames, time.monotonic() - t0)


def _close_quietly(writer: CrashSafeWriter) -> None:
    """Close on an interrupt; a write error here must not hide the interrupt."""
    try:
        writer.close()
    except RecordingWriteError:
        writer.abort()


def _fit_channel(msg: can.Message) -> None:
    """BLF stores the channel as a 16-bit number taken from the trailing digits
    of the bus's channel name; a name such as a virtual bus's
    ``bench-demo-5a70123`` gives 70123 and the writer raises. Such a channel
    is written as the format's default channel instead (in place)."""
    number = can.util.channel2int(msg.channel)
    if number is not None and not 0 <= number <= 0xFFFF:
        msg.channel = None


# ----------------------------------------------------------------------------- reading

@dataclass
class Recording:
    """The frames of one recording file.

    :ivar end_note: None for a complete file, else one sentence saying where
        a truncated or unclosed file ends (the frames are those before it).
    """

    path: Path
    frames: list[can.Message]
    end_note: str | None = None


def read_recording(path: str | Path) -> Recording:
    """All complete frames of a recording, also of one truncated by a crash
    (RecordingError if nothing of it can be read)."""
    path = check_format(path, for_writing=False)
    suffix = path.suffix.lower()
    source, note = path, None
    if suffix == ".mf4" and journal_path(path).is_file():
        source, suffix = journal_path(path), ".log"
        note = f"was not closed (recorder stopped without closing it); read from its journal {source.name}"
    try:
        reader, cut = _open_reader(source, suffix)
    except Exception as exc:  # third-party readers raise their own types on corrupt files
        raise _unreadable(path, exc) from None
    frames: list[can.Message] = []
    error = None
    try:
        with reader:
            for msg in reader:
                frames.append(msg)
    except Exception as exc:  # a truncated or corrupt tail: keep what came before
        error = exc
    if error is not None and not frames:
        raise _unreadable(path, error)
    where = cut or (f"unreadable after frame {len(frames)} ({type(error).__name__}: {error})"
                    if error is not None else None)
    if where:
        note = f"{note}; {where}" if note else f"ends early: {where}"
    if note:
        last = f"the last complete frame at t={frames[-1].timestamp:.6f}" if frames else "no frames"
        note = f"{path}: {note}; {len(frames)} frames read, {last}"
    return Recording(path, frames, note)


def read_frames(path: str | Path) -> list[can.Message]:
    """All complete frames of a recording (RecordingError if it cannot be read)."""
    return read_recording(path).frames


def _unreadable(path: Path, exc: Exception) -> RecordingError:
    return RecordingError(f"{path}: not a readable {path.suffix} recording: {type(exc).__name__}: {exc}")


def _open_reader(path: Path, suffix: str):
    """(python-can reader, where the file is cut or None) for a possibly truncated file."""
    reader_class = MESSAGE_READERS[suffix]
    if suffix in TEXT_FORMATS:
        data = path.read_bytes()
        end = data.rfind(b"\n") + 1
        cut = (f"partial last line at byte {end} of {len(data)}" if end < len(data) else None)
        return reader_class(io.StringIO(data[:end].decode("utf-8", errors="replace"))), cut
    if suffix == ".blf":
        return reader_class(str(path)), _blf_cut(path)
    return reader_class(str(path)), None


def _blf_cut(path: Path) -> str | None:
    """Where a BLF file's last object is incomplete (None if every object is whole)."""
    size = path.stat().st_size
    if size < _BLF_FILE_HEADER_SIZE:
        return f"file header incomplete ({size} bytes)"
    with path.open("rb") as f:
        pos = _BLF_FILE_HEADER_SIZE
        while pos < size:
            f.seek(pos)
            head = f.read(_BLF_OBJ_HEADER.size)
            if len(head) < _BLF_OBJ_HEADER.size:
                return f"incomplete object header at byte {pos} of {size}"
            obj_size = _BLF_OBJ_HEADER.unpack(head)[3]
            if obj_size < _BLF_OBJ_HEADER.size:
                return f"corrupt object at byte {pos} of {size}"
            if pos + obj_size > size:
                return f"incomplete container at byte {pos} of {size} (frames in its complete part read)"
            pos += obj_size + obj_size % 4
    return None


# ----------------------------------------------------------------------------- replay, decode

def replay(frames: list[can.Message], bus: can.BusABC, speed: float | None = 1.0,
           on_frame: Callable[[int], None] | None = None,
           stop: threading.Event | None = None) -> int:
    """Send recorded frames onto ``bus`` with python-can's ``MessageSync`` (the
    player's timing), their time scaled by ``speed`` (``None``: as fast as
    possible). Returns the number of frames sent."""
    stop = stop or threading.Event()
    t0 = frames[0].timestamp if frames else 0.0
    scaled = [can.Message(timestamp=t0 + (m.timestamp - t0) / (speed or 1.0),
                          arbitration_id=m.arbitration_id, data=m.data, dlc=m.dlc,
                          is_extended_id=m.is_extended_id, is_remote_frame=m.is_remote_frame,
                          is_fd=m.is_fd, bitrate_switch=m.bitrate_switch) for m in frames]
    sent = 0
    for msg in can.MessageSync(scaled, timestamps=speed is not None, gap=0.0):
        if stop.is_set():
            break
        bus.send(msg)
        sent += 1
        if on_frame is not None:
            on_frame(sent)
    return sent


@dataclass(frozen=True)
class DecodedFrame:
    """One recorded frame decoded through the DBC (``name`` None for unknown ids)."""

    timestamp: float
    arbitration_id: int
    name: str | None
    signals: dict | None
    error: str | None
    data: bytes


def decode_frames(frames: list[can.Message], db: cantools.database.Database) -> Iterator[DecodedFrame]:
    """Decode each frame through the DBC; unknown ids and undecodable payloads
    are reported in ``error`` instead of raising."""
    for msg in frames:
        data = bytes(msg.data)
        try:
            spec = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            yield DecodedFrame(msg.timestamp, msg.arbitration_id, None, None, "unknown id", data)
            continue
        try:
            signals = spec.decode(data, decode_choices=True)
        except Exception as exc:  # cantools raises several types for bad payloads
            yield DecodedFrame(msg.timestamp, msg.arbitration_id, spec.name, None,
                               f"cannot decode: {exc}", data)
            continue
        yield DecodedFrame(msg.timestamp, msg.arbitration_id, spec.name, dict(signals), None, data)
