"""Base-value look-up table (Eqs. 17-18): interpolation, files, learning."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from ecu_emulator.controller.lookup_table import (FORMAT_NAME, LUTGrid, LookupTable, Stop,
                                                  parameter_hash)

US = 1e-6
GRID = LUTGrid(u_supply_V=(10.0, 12.0, 14.0), p_gas_bar=(7.0, 8.0, 9.0, 10.0),
               coil_temp_C=(20.0, 60.0, 100.0))


def affine(u, p, T):
    """Trilinear interpolation reproduces any affine function exactly."""
    t_p_o = 300 * US - 10 * US * (u - 12) + 5 * US * (p - 8) + 0.2 * US * (T - 20)
    t_b_o = 80 * US - 3 * US * (u - 12) + 2 * US * (p - 8)
    t_p_c = 250 * US + 4 * US * (u - 12) - 8 * US * (p - 8) + 0.1 * US * (T - 20)
    t_b_c = 120 * US + 1 * US * (p - 8)
    return t_p_o, t_b_o, t_p_c, t_b_c


def bumpy(u, p, T):
    """Non-affine: products and squares."""
    return (300 * US + US * u * p, 80 * US + 0.01 * US * T * T,
            250 * US + US * (u - 12) ** 2, 100 * US + 0.1 * US * p * T)


@pytest.fixture
def lut():
    return LookupTable.from_function(GRID, bumpy, source="unit test", plant_hash="abc123")


def test_exact_at_nodes(lut):
    U, P, T = GRID.axes
    for u in U:
        for p in P:
            for t in T:
                ref = np.array(bumpy(u, p, t)).reshape(2, 2)
                np.testing.assert_allclose(lut.lookup(u, p, t, Stop.OPENING), ref[0], rtol=1e-12)
                np.testing.assert_allclose(lut.lookup(u, p, t, "closing"), ref[1], rtol=1e-12)


def test_affine_functions_are_reproduced_between_nodes():
    t = LookupTable.from_function(GRID, affine)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(10, 14, 200), rng.uniform(7, 10, 200),
                           rng.uniform(20, 100, 200)])
    got = t.lookup_many(pts)
    ref = np.array([affine(*x) for x in pts]).reshape(-1, 2, 2)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)


def test_linear_between_two_nodes_along_each_axis(lut):
    a = lut.lookup(12.0, 8.0, 60.0, Stop.CLOSING)
    b = lut.lookup(14.0, 8.0, 60.0, Stop.CLOSING)
    for f in (0.0, 0.25, 0.5, 0.9, 1.0):
        np.testing.assert_allclose(lut.lookup(12.0 + 2 * f, 8.0, 60.0, Stop.CLOSING),
                                   (1 - f) * a + f * b, rtol=1e-12)
    a = lut.lookup(12.0, 8.0, 60.0, Stop.OPENING)
    b = lut.lookup(12.0, 8.0, 100.0, Stop.OPENING)
    np.testing.assert_allclose(lut.lookup(12.0, 8.0, 70.0, Stop.OPENING), 0.75 * a + 0.25 * b,
                               rtol=1e-12)


def test_clamped_outside_the_grid(lut):
    np.testing.assert_allclose(lut.lookup(5.0, 8.0, 60.0, Stop.OPENING),
                               lut.lookup(10.0, 8.0, 60.0, Stop.OPENING))
    np.testing.assert_allclose(lut.lookup(30.0, 20.0, 200.0, Stop.CLOSING),
                               lut.lookup(14.0, 10.0, 100.0, Stop.CLOSING))
    np.testing.assert_allclose(lut.lookup(11.0, 3.0, -40.0, Stop.OPENING),
                               lut.lookup(11.0, 7.0, 20.0, Stop.OPENING))


def test_single_point_axis_is_constant_along_it():
    g = LUTGrid(u_supply_V=(12.0,), p_gas_bar=(8.0, 9.0), coil_temp_C=(20.0,))
    t = LookupTable.from_function(g, affine)
    np.testing.assert_allclose(t.lookup(9.0, 8.5, 80.0, Stop.OPENING),
                               np.array(affine(12.0, 8.5, 20.0))[:2], rtol=1e-12)


def test_base_values_accepts_operating_point_objects(lut):
    @dataclass(frozen=True)
    class OP:                           # like ecu_emulator.plant.OperatingPoint
        u_supply_V: float = 12.0
        p_gas_bar: float = 9.3
        coil_temp_C: float = 58.7

    @dataclass(frozen=True)
    class OPK:
        u_supply_V: float = 12.0
        p_gas_bar: float = 9.3
        coil_temp_K: float = 58.7 + 273.15

    np.testing.assert_allclose(lut.base_values(OP(), "opening"), lut.lookup(12.0, 9.3, 58.7, "opening"))
    np.testing.assert_allclose(lut.base_values(OPK(), "opening"), lut.base_values(OP(), "opening"))


def test_bad_grids_and_values_are_refused():
    with pytest.raises(ValueError, match="strictly increasing"):
        LUTGrid(u_supply_V=(12.0, 10.0))
    with pytest.raises(ValueError, match="shape"):
        LookupTable(GRID, np.zeros((2, 2, 2, 2, 2)))
    with pytest.raises(ValueError, match=">= 0"):
        LookupTable(GRID, -np.ones(GRID.shape + (2, 2)))
    with pytest.raises(ValueError, match="expected"):
        LookupTable.from_function(GRID, lambda u, p, T: (1.0, 2.0))


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_save_load_round_trip(tmp_path, lut, suffix):
    lut.learn((12.5, 8.4, 70.0), Stop.OPENING, (400 * US, 90 * US))
    path = lut.save(tmp_path / f"lut{suffix}")
    back = LookupTable.load(path)
    np.testing.assert_array_equal(back.values, lut.values)
    np.testing.assert_array_equal(back.original_values, lut.original_values)
    assert back.grid == lut.grid
    assert (back.source, back.plant_hash, back.n_learned) == ("unit test", "abc123", 1)
    assert back.metadata() == lut.metadata()
    back.reset()
    np.testing.assert_array_equal(back.values, lut.original_values)


def test_json_file_is_self_describing(tmp_path, lut):
    doc = json.loads(lut.save(tmp_path / "t.json").read_text())
    assert doc["format"] == FORMAT_NAME
    assert doc["units"]["coil_temp_C"] == "degC" and doc["units"]["t_p"] == "s"
    assert doc["grid"]["p_gas_bar"] == [7.0, 8.0, 9.0, 10.0]
    assert doc["stops"] == ["opening", "closing"] and doc["fields"] == ["t_p", "t_b"]


def test_load_errors_are_one_clear_message(tmp_path):
    with pytest.raises(ValueError, match="no such table file"):
        LookupTable.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read base-value table"):
        LookupTable.load(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a base-value table"):
        LookupTable.load(other)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 50)
    with pytest.raises(ValueError, match="cannot read"):
        LookupTable.load(junk)
    with pytest.raises(ValueError, match="use .json or .npz"):
        LookupTable.load(tmp_path / "t.csv")


def test_learning_moves_toward_the_converged_value_and_a_revisit_starts_closer(lut):
    op = (12.7, 8.3, 45.0)                           # between nodes
    start = lut.lookup(*op, Stop.CLOSING)
    y_opt = start + np.array([40 * US, -15 * US])    # what the optimiser converged to
    after = lut.learn(op, Stop.CLOSING, y_opt)
    err0 = np.linalg.norm(y_opt - start)
    err1 = np.linalg.norm(y_opt - after)
    assert err1 == pytest.approx((1 - lut.learning_rate) * err0, rel=1e-9)
    # A later return to the same operating point starts there (closer).
    np.testing.assert_allclose(lut.lookup(*op, Stop.CLOSING), after)
    # Repeated convergence to the same value converges the table to it.
    for _ in range(30):
        lut.learn(op, Stop.CLOSING, y_opt)
    np.testing.assert_allclose(lut.lookup(*op, Stop.CLOSING), y_opt, atol=1e-12)
    # The other stop is untouched.
    np.testing.assert_array_equal(lut.values[..., 0, :], lut.original_values[..., 0, :])


def test_learning_is_local_and_weighted(lut):
    op = (12.0, 8.0, 20.0)                           # exactly on a node
    y = lut.lookup(*op, Stop.OPENING) + np.array([20 * US, 0.0])
    lut.learn(op, Stop.OPENING, y, weight=0.5)       # eta = 0.25
    dev = lut.learned_deviation()[..., 0, 0]
    assert dev[1, 1, 0] == pytest.approx(0.25 * 20 * US)
    assert np.count_nonzero(dev) == 1                # only that node moved
    lut.learn(op, Stop.OPENING, y, weight=0.0)       # no weight, no change
    assert lut.learned_deviation()[1, 1, 0, 0, 0] == pytest.approx(0.25 * 20 * US)
    far = lut.lookup(10.0, 10.0, 100.0, Stop.OPENING)
    np.testing.assert_array_equal(far, lut.original_values[0, 3, 2, 0])


def test_learning_is_bounded_and_never_negative():
    t = LookupTable.constant(300 * US, 20 * US, 250 * US, 10 * US, grid=GRID,
                             max_deviation_s=50 * US, learning_rate=1.0)
    for _ in range(5):
        t.learn((12.0, 8.0, 60.0), Stop.OPENING, (900 * US, 0.0))
        t.learn((12.0, 8.0, 60.0), Stop.CLOSING, (250 * US, -1e-3))
    assert np.max(t.learned_deviation()) <= 50 * US + 1e-18
    assert np.min(t.values) >= 0.0


def test_reset_restores_the_original(lut):
    orig = lut.values.copy()
    for k in range(10):
        lut.learn((10 + 0.4 * k, 7 + 0.3 * k, 20 + 8 * k), Stop.OPENING, (500 * US, 50 * US))
    assert not np.array_equal(lut.values, orig)
    lut.reset()
    np.testing.assert_array_equal(lut.values, orig)
    assert lut.n_learned == 0


def test_tables_are_read_only_views(lut):
    with pytest.raises(ValueError):
        lut.values[0, 0, 0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        lut.original_values[0, 0, 0, 0, 0] = 1.0


def test_parameter_hash_is_stable_and_sensitive():
    @dataclass(frozen=True)
    class P:
        a: float = 1.0
        b: tuple = (1, 2)
        c: np.ndarray = None

    h1 = parameter_hash(P(c=np.array([1.0, 2.0])))
    assert h1 == parameter_hash(P(c=np.array([1.0, 2.0])))
    assert h1 != parameter_hash(P(a=1.0 + 1e-12, c=np.array([1.0, 2.0])))
    assert len(h1) == 16
