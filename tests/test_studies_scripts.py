"""The calibration grid and the brake-pulse landscape on the study engine:
a 2-worker LocalCluster gives the serial tables and maps bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecu_emulator.controller.calibration import SearchSpace, calibrate
from ecu_emulator.controller.lookup_table import LUTGrid
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector
from ecu_emulator.studies.engine import EngineConfig, open_client
from ecu_emulator.studies.landscape import sweep, sweep_study
from scripts_module import load_script

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _script(name: str):
    return load_script(name)


@pytest.fixture(scope="module")
def client():
    with open_client(EngineConfig(workers=2, progress=False)) as c:
        c.wait_for_workers(2, timeout=120)
        yield c


def test_calibrate_lut_on_two_workers_writes_the_serial_table(tmp_path):
    """scripts/calibrate_lut.py on a 2-worker LocalCluster against the
    library's serial calibrate() on a 1 x 1 x 2 grid (one node hot enough
    to be extrapolated)."""
    out = tmp_path / "lut.json"
    rc = _script("calibrate_lut").main(["--grid", "1", "1", "2", "--quick", "--workers", "2",
                                        "--out", str(out)])
    assert rc == 0
    grid = LUTGrid((10.0,), (6.0,), (-20.0, 160.0))
    serial = calibrate(grid, space=SearchSpace(coarse_s=40e-6, fine_s=10e-6), verbose=False)
    ref = tmp_path / "serial.json"
    serial.save(ref)
    assert _table(out) == _table(ref)
    assert _table(out.with_name("lut.onset.json")) == _table(ref.with_name("serial.onset.json"))


def _table(path: Path) -> dict:
    """A saved table without its creation time stamp."""
    doc = json.loads(path.read_text())
    doc.pop("created")
    return doc


def test_landscape_rows_on_two_workers_equal_one_batch(client):
    params, op, base = default_injector(), OperatingPoint(), DrivePattern()
    for stop, tp in (("pole", np.arange(1.2e-3, 1.6e-3, 60e-6)),
                     ("seat", np.arange(0.8e-3, 1.1e-3, 60e-6))):
        tb = np.arange(0.2e-3, 0.7e-3, 60e-6)
        w, v = sweep(params, op, base, stop, tp, tb)
        w2, v2, res = sweep_study(params, op, base, stop, tp, tb,
                                  EngineConfig(progress=False), client=client)
        assert res.ok and len(res.outcomes) == len(tp)
        assert np.array_equal(w, w2, equal_nan=True) and np.array_equal(v, v2, equal_nan=True)
        assert np.isfinite(w).sum() > 0
