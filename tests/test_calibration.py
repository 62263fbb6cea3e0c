"""The offline calibration of the base-value table (ecu_emulator.controller.calibration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu_emulator.controller.calibration import (NO_RIPPLE, SearchSpace, calibrate,
                                                 ripple_quadrature, search)
from ecu_emulator.controller.lookup_table import LUTGrid, Stop
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, make_effect

pytestmark = pytest.mark.slow
COARSE = SearchSpace(coarse_s=40e-6, fine_s=10e-6)


def test_ripple_rule_has_the_ripples_mean_and_variance():
    rule = ripple_quadrature(0.005)
    e = np.array([x for x, _ in rule])
    w = np.array([w for _, w in rule])
    assert w.sum() == pytest.approx(1.0)
    assert w @ e == pytest.approx(0.0, abs=1e-15)
    assert w @ e**2 == pytest.approx(0.005**2)
    assert w @ e**4 == pytest.approx(3 * 0.005**4)           # a normal's fourth moment
    assert ripple_quadrature(0.0) == NO_RIPPLE


def test_seven_point_ripple_rule_has_the_normals_moments_to_the_twelfth():
    """The oracle's rule (studies.metrics): 7 Gauss-Hermite points integrate a
    normal's moments exactly up to degree 13; the 3-point default is kept."""
    rule = ripple_quadrature(0.005, 7)
    e = np.array([x for x, _ in rule]) / 0.005
    w = np.array([w for _, w in rule])
    assert len(rule) == 7 and w.sum() == pytest.approx(1.0)
    for k, m in ((1, 0.0), (2, 1.0), (4, 3.0), (6, 15.0), (8, 105.0), (12, 10395.0)):
        assert w @ e**k == pytest.approx(m, abs=1e-9, rel=1e-9)
    assert ripple_quadrature(0.005, 3) == ripple_quadrature(0.005)


def test_best_achievable_under_ripple_is_an_expectation():
    """With a rail-pressure ripple the best achievable energy is the minimum
    of the expected energy: above the ripple-free minimum, which sits at a
    cliff that the ripple moves; the no-brake energy hardly changes."""
    op = OperatingPoint(13.5, 9.3, 58.7)
    nom = default_injector()
    plain_o, plain_c = search([nom], op, DrivePattern(), COARSE, relative=False, robust=False)
    rip_o, rip_c = search([nom], op, DrivePattern(), COARSE, relative=False, robust=False,
                          ripple=ripple_quadrature(0.005))
    # the optimum sits at a cliff that the ripple moves: on average it is worse
    assert rip_o.w > plain_o.w and rip_c.w > plain_c.w
    assert rip_o.w_no_brake == pytest.approx(plain_o.w_no_brake, rel=0.05)
    assert math.isfinite(rip_o.t_p_s) and rip_o.t_b_s > 0


def test_table_on_a_model_with_an_effect_differs_and_says_so():
    """The measured-data loop calibrates on the model it identified: the
    effect must reach the search (a strong stop adhesion delays the release,
    so the closing brake moves) and be named in the table's source."""
    grid = LUTGrid((12.0,), (9.3,), (58.7,))
    plain = calibrate(grid, space=COARSE, verbose=False)
    glued = calibrate(grid, space=COARSE, verbose=False,
                      effects=(make_effect("stop_adhesion", 6.0),))
    assert "stop_adhesion" in glued.relative.source and "stop_adhesion" not in plain.relative.source
    on_plain = plain.onsets.lookup(12.0, 9.3, 58.7, Stop.CLOSING)[0]
    on_glued = glued.onsets.lookup(12.0, 9.3, 58.7, Stop.CLOSING)[0]
    assert on_glued > on_plain + 5e-6                        # the needle lets go later


def test_node_where_no_brake_helps_is_extrapolated_from_below():
    """10 V, 11 bar: at 40 degC the valve opens and a brake cuts W; at 130
    degC it barely opens and no brake helps. That node takes the value of
    the feasible node below instead of an arbitrary short brake."""
    grid = LUTGrid((10.0,), (11.0,), (40.0, 130.0))
    table = calibrate(grid, space=COARSE, verbose=False)
    cold = table.relative.lookup(10.0, 11.0, 40.0, Stop.OPENING)
    hot = table.relative.lookup(10.0, 11.0, 130.0, Stop.OPENING)
    assert hot == pytest.approx(cold)
    assert cold[1] > 100e-6                                  # a real brake at the feasible node
