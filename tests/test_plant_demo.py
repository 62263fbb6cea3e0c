"""The README's main command, ``bench-tool demo``: the emulator and the bench in
one process, then the plant's transients. Checked from what it leaves behind:
its recording holds the scenario it reports (12 V, the supply step to 10 V with
the supervisor's reinitialisation, the bench's reinit of cylinder 1), its plots
are real images, and its table shows the brake pulses' effect."""

import io
import re
import sys

import can
import cantools
import matplotlib.image
import numpy as np
import pytest

from bench_tool.cli import main
from bench_tool.client import find_dbc

PNG = b"\x89PNG\r\n\x1a\n"


def _table_row(out: str, name: str) -> list[float]:
    """The numbers of the plant table's row ``name`` (the whole first cell)."""
    m = re.search(rf"^[│┃]\s+{name} [│┃](.*)$", out, re.M)
    assert m, f"no table row {name!r} in:\n{out}"
    return [float(x) for x in re.findall(r"[-\d.]+(?:e[-+]\d+)?", m.group(1))]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("demo")
    capture = pytest.MonkeyPatch()     # capsys is per test; the demo runs once
    buf = io.StringIO()
    capture.setattr(sys, "stdout", buf)
    try:
        code = main(["demo", "--out-dir", str(out_dir), "--plain"])
    finally:
        capture.undo()
    return code, buf.getvalue(), out_dir


def test_demo_exits_0_and_its_table_shows_the_brake_pulses_effect(demo):
    code, out, _ = demo
    assert code == 0, out
    free, braked = _table_row(out, "no brake pulses"), _table_row(out, "brake pulses")
    # columns: t_open, v_open, n_open, W_open, v_close, n_close, W_close
    assert braked[3] < free[3] / 10 and braked[6] < free[6] / 10
    assert abs(braked[1]) < abs(free[1]) / 2 and abs(braked[4]) < abs(free[4]) / 2


def test_demo_recording_holds_the_scenario(demo):
    _, _, out_dir = demo
    db = cantools.database.load_file(str(find_dbc()))
    env, state = db.get_message_by_name("BENCH_OpPointEnv"), db.get_message_by_name("ECU_OptimiserState")
    frames = list(can.LogReader(str(out_dir / "demo.blf")))
    assert len(frames) > 500
    supply = [env.decode(f.data)["U_supply_V"] for f in frames if f.arbitration_id == env.frame_id]
    assert supply[0] == pytest.approx(12.0) and supply[-1] == pytest.approx(10.0)
    reasons = {}     # cylinder -> the reinit reasons (opening) in the order they appear
    for f in frames:
        if f.arbitration_id == state.frame_id:
            v = state.decode(f.data)
            seq = reasons.setdefault(int(v["Cylinder"]), [])
            if not seq or seq[-1] != str(v["ReinitReason_open"]):
                seq.append(str(v["ReinitReason_open"]))
    assert sorted(reasons) == [1, 2, 3, 4]
    assert all("supply_voltage" in seq for seq in reasons.values()), reasons
    assert reasons[1][-1] == "bench_request", reasons


@pytest.mark.parametrize("name", ["energies.png", "patterns.png", "transients.png"])
def test_demo_plots_are_images_with_content(demo, name):
    _, _, out_dir = demo
    path = out_dir / name
    assert path.read_bytes()[:8] == PNG
    img = matplotlib.image.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 300
    # not a blank canvas: curves, axes and text in several colours
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 20
