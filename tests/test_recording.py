"""Record -> replay -> decode round trips in every python-can format, through
the real DBC on python-can's virtual bus; bad files end in one clear message."""

import threading
import uuid

import can
import cantools
import pytest

from bench_tool.cli import main
from bench_tool.client import find_dbc
from bench_tool.recording import RecordingError, decode_frames, read_frames, record, replay

FORMATS = [".asc", ".blf", ".csv", ".log", ".trc", ".mf4"]


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(find_dbc()), strict=True)


def ecu_like_frames(db, n_cycles=5):
    """Frames of the ECU's per-injection reports, encoded through the DBC."""
    frames = []
    for cycle in range(n_cycles):
        for cyl in (1, 3, 4, 2):
            values = {
                "ECU_PulsePattern": dict(E2E_CRC=0, E2E_Counter=cycle % 15, Cylinder=cyl,
                                         t_p_o_us=1400 + cycle, t_b_o_us=300, t_p_c_us=950, t_b_c_us=600 - cycle),
                "ECU_Energy": dict(E2E_CRC=0, E2E_Counter=cycle % 15, Cylinder=cyl,
                                   W_open=0.004 / (cycle + 1), W_close=0.01 / (cycle + 1)),
            }
            for name, sig in values.items():
                msg = db.get_message_by_name(name)
                frames.append(can.Message(arbitration_id=msg.frame_id, data=msg.encode(sig),
                                          is_extended_id=False))
    return frames


def channel():
    return f"test-rec-{uuid.uuid4().hex}"


def test_mf4_recording_of_a_bus_whose_channel_number_exceeds_255(tmp_path, db):
    """MF4 stores the bus channel as uint8; python-can takes the trailing number of
    a channel name (``...-455``), so a recording of such a bus failed at close
    (OverflowError, seen in a shuffled run with a random channel name ending in
    digits). Now every frame is written, on channel 0."""
    ch = f"{channel()}-455"
    path = tmp_path / "rec.mf4"
    frames = ecu_like_frames(db)
    with can.Bus(interface="virtual", channel=ch) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        result = {}
        t = threading.Thread(target=lambda: result.update(stats=record(rx, path,
                                                                        max_frames=len(frames))))
        t.start()
        for f in frames:
            tx.send(f)
        t.join(timeout=120)
    assert not t.is_alive() and result["stats"].frames == len(frames)
    back = read_frames(path)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == \
        [(m.arbitration_id, bytes(m.data)) for m in frames]


@pytest.mark.parametrize("suffix", FORMATS)
def test_record_replay_decode_round_trip(tmp_path, db, suffix):
    ch = channel()
    path = tmp_path / f"rec{suffix}"
    frames = ecu_like_frames(db)
    with can.Bus(interface="virtual", channel=ch) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        stop = threading.Event()
        result = {}
        t = threading.Thread(target=lambda: result.update(stats=record(rx, path, stop=stop,
                                                                        max_frames=len(frames))))
        t.start()
        for f in frames:
            tx.send(f)
        # generous (load): the recorder ends at max_frames; the MF4 writer builds
        # its file at close, which took over 10 s in a loaded run
        t.join(timeout=120)
        stop.set()
        t.join(timeout=10)
    assert not t.is_alive(), "the recorder did not end"
    assert result["stats"].frames == len(frames)
    back = read_frames(path)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in frames]
    decoded = list(decode_frames(back, db))
    assert all(d.error is None for d in decoded)
    energies = [d.signals["W_open"] for d in decoded if d.name == "ECU_Energy"]
    assert energies[0] == pytest.approx(0.004, abs=1e-7)
    # replay onto another bus: the same frames arrive, in order
    ch2 = channel()
    with can.Bus(interface="virtual", channel=ch2) as out, can.Bus(interface="virtual", channel=ch2) as sink:
        assert replay(back, out, speed=None) == len(frames)
        got = [sink.recv(timeout=1.0) for _ in frames]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in frames]


def test_decode_and_plot_commands(tmp_path, db, capsys):
    path = tmp_path / "rec.log"
    with can.Logger(str(path)) as writer:
        for f in ecu_like_frames(db, n_cycles=8):
            writer(f)
        writer(can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False))
    assert main(["decode", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ECU_Energy" in out and "W_open=" in out and "unknown id" in out
    assert main(["plot", str(path), "--out-dir", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "energies.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "plots" / "patterns.png").exists()
    assert (tmp_path / "plots" / "transients.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("name, content, needle", [
    ("x.xyz", b"", "unsupported log format"),
    ("missing.asc", None, "no such file"),
    ("broken.blf", b"this is not a blf file at all" * 10, "not a readable .blf recording"),
])
def test_bad_recordings_give_one_clear_message(tmp_path, name, content, needle, capsys):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RecordingError, match=needle):
        read_frames(path)
    assert main(["decode", str(path)]) == 2
    assert needle in capsys.readouterr().out


def test_record_to_unwritable_place_is_a_clear_error(tmp_path):
    ch = channel()
    with can.Bus(interface="virtual", channel=ch) as bus:
        with pytest.raises(RecordingError, match="cannot write"):
            record(bus, tmp_path / "no" / "such" / "dir" / "x.asc", max_frames=1)


@pytest.mark.parametrize("suffix", FORMATS)
def test_a_channel_name_ending_in_a_large_number_still_records(tmp_path, db, suffix):
    """A virtual bus named like ``...-5a70123`` (the demo's uuid names) gives the
    BLF writer channel 70123, beyond its 16-bit field: every frame is still written."""
    ch = f"test-rec-{uuid.uuid4().hex[:6]}-70123"
    path = tmp_path / f"rec{suffix}"
    frames = ecu_like_frames(db)[:8]
    with can.Bus(interface="virtual", channel=ch) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        for f in frames:
            tx.send(f)
        stats = record(rx, path, max_frames=len(frames), duration_s=5.0)
    assert stats.frames == len(frames)
    back = read_frames(path)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == \
        [(m.arbitration_id, bytes(m.data)) for m in frames]
