"""Record, replay and decode CAN traffic in python-can's log formats.

The format follows the file suffix, exactly as python-can's own
``can.Logger``/``can.LogReader`` choose it: ``.asc``, ``.blf``, ``.csv``,
``.log``, ``.trc`` and ``.mf4`` (the last only where asammdf is installed).
Decoding goes through the DBC only (cantools), so a recording from a real
ECU decodes the same way.
"""

from __future__ import annotations

import importlib.util
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import can
import cantools

#: Suffixes this tool records and replays (python-can's writers and readers).
FORMATS = (".asc", ".blf", ".csv", ".log", ".trc", ".mf4")


class RecordingError(Exception):
    """A recording that cannot be written or read; the message says why."""


def check_format(path: str | Path, for_writing: bool) -> Path:
    """The path, if its suffix is a supported log format (RecordingError otherwise)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise RecordingError(f"{path}: unsupported log format {suffix or '(no suffix)'!r}; "
                             f"use one of {', '.join(FORMATS)}")
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise RecordingError(f"{path}: .mf4 needs the asammdf package (pip install asammdf)")
    if not for_writing and not path.is_file():
        raise RecordingError(f"{path}: no such file")
    return path


@dataclass
class RecordStats:
    """What a recording run wrote."""

    path: Path
    frames: int
    duration_s: float


def record(bus: can.BusABC, path: str | Path, stop: threading.Event | None = None,
           duration_s: float | None = None, max_frames: int | None = None,
           on_frame: Callable[[int], None] | None = None) -> RecordStats:
    """Write every frame received on ``bus`` to ``path`` until ``stop`` is set,
    ``duration_s`` [s] has passed or ``max_frames`` were written.

    The writer is closed in every case (also on KeyboardInterrupt), so what
    was received is on disk.
    """
    path = check_format(path, for_writing=True)
    stop = stop or threading.Event()
    try:
        writer = can.Logger(str(path))
    except OSError as exc:
        raise RecordingError(f"{path}: cannot write: {exc.strerror or exc}") from None
    frames = 0
    t0 = time.monotonic()
    try:
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            if max_frames is not None and frames >= max_frames:
                break
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            _fit_channel(msg)
            writer(msg)
            frames += 1
            if on_frame is not None:
                on_frame(frames)
    finally:
        writer.stop()
    return RecordStats(path, frames, time.monotonic() - t0)


def _fit_channel(msg: can.Message) -> None:
    """BLF stores the channel as a 16-bit number taken from the trailing digits
    of the bus's channel name; a name such as a virtual bus's
    ``bench-demo-5a70123`` gives 70123 and the writer raises. Such a channel
    is written as the format's default channel instead (in place)."""
    number = can.util.channel2int(msg.channel)
    if number is not None and not 0 <= number <= 0xFFFF:
        msg.channel = None


def read_frames(path: str | Path) -> list[can.Message]:
    """All frames of a recording (RecordingError with the reason if it cannot be read)."""
    path = check_format(path, for_writing=False)
    try:
        with can.LogReader(str(path)) as reader:
            return list(reader)
    except (ValueError, OSError, IndexError, KeyError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable {path.suffix} recording: {exc}") from None
    except Exception as exc:  # third-party readers raise their own types on corrupt files
        raise RecordingError(f"{path}: not a readable {path.suffix} recording: "
                             f"{type(exc).__name__}: {exc}") from None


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
