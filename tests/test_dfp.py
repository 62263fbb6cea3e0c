"""DFP optimiser (paper sections 5.1-5.2): pure core and ask/tell machine."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_emulator.controller.dfp import (DFPConfig, DFPOptimiser, DFPState, PatternBounds,
                                         SearchMode, dfp_direction, dfp_minimise, dfp_update)

US = 1e-6
UNIT = 10 * US                              # default scale: 1 unit = 10 us
Y_STAR = np.array([350 * US, 80 * US])      # minimum of the test bowls [s]
H = np.array([[2.0, 0.8], [0.8, 1.0]])      # Hessian in scaled units [W/unit^2]
BOX = PatternBounds((0.0, 0.0), (1e-3, 300 * US))
Y0 = (200 * US, 150 * US)


def quad(y, y_star=Y_STAR, W_min=1.0):
    """Quadratic bowl, W_min at y_star, curvature H per (10 us)^2."""
    z = (np.asarray(y) - y_star) / UNIT
    return 0.5 * z @ H @ z + W_min


def banana(y, weight=2.0, size=10.0):
    """Rosenbrock-like curved valley, minimum 0.5 at Y_STAR + size units;
    weight 2/size 10: condition ~60 at the minimum, weight 5/size 5: ~130."""
    a, b = (np.asarray(y) - Y_STAR) / UNIT / size
    return (1.0 - a) ** 2 + weight * (b - a * a) ** 2 + 0.5


def drive(opt, W, n, rng=None, sigma=0.0, spikes=(), record=None):
    """Run n engine cycles; multiplicative noise sigma; spikes maps cycle -> factor."""
    spikes = dict(spikes)
    for k in range(n):
        y = opt.ask()
        if record is not None:
            record.append((y.copy(), opt.state, opt.snapshot().y_j))
        w = W(y)
        if sigma:
            w *= 1.0 + sigma * rng.standard_normal()
        if k in spikes:
            w *= spikes[k]
        opt.tell(w)
    return opt


def units(y):
    return np.asarray(y) / UNIT


# ----------------------------------------------------------------- pure core

def test_dfp_update_secant_condition_and_positive_definite():
    rng = np.random.default_rng(1)
    for _ in range(50):
        A = rng.normal(size=(2, 2))
        C = A @ A.T + 0.1 * np.eye(2)
        p = rng.normal(size=2)
        q = rng.normal(size=2)
        if p @ q <= 0:
            q = -q
        C1, ok = dfp_update(C, p, q)
        assert ok
        np.testing.assert_allclose(C1 @ q, p, rtol=1e-9, atol=1e-12)   # C_{j+1} q_j = p_j
        np.testing.assert_allclose(C1, C1.T)
        assert np.all(np.linalg.eigvalsh(C1) > 0)


def test_dfp_update_skipped_without_positive_curvature():
    C = np.eye(2)
    C1, ok = dfp_update(C, np.array([1.0, 0.0]), np.array([-1.0, 0.2]))
    assert not ok
    np.testing.assert_array_equal(C1, C)


def _exact_line_min(Hm):
    def line_min(y, d):
        g = Hm @ y      # quadratic 0.5 y^T H y, minimum at 0
        return -(g @ d) / (d @ Hm @ d)
    return line_min


def test_one_pass_of_two_exact_line_minimisations_reaches_minimum():
    """Paper section 5.1: on a quadratic, one pass of two line minimisations
    along the DFP directions lands exactly on the minimum, for any start
    point and any positive definite Hessian."""
    rng = np.random.default_rng(7)
    for _ in range(100):
        A = rng.normal(size=(2, 2))
        Hm = A @ A.T + 0.05 * np.eye(2)
        y0 = rng.normal(scale=20.0, size=2)
        trace = dfp_minimise(lambda y, Hm=Hm: Hm @ y, _exact_line_min(Hm), y0, n_passes=1)
        assert trace.passes == 1
        assert len(trace.points) == 3            # y_1, y_2, y_3
        np.testing.assert_allclose(trace.y, 0.0, atol=1e-8 * (1 + np.abs(y0).max()))
        # The two directions are H-conjugate.
        d1 = trace.points[1] - trace.points[0]
        d2 = trace.points[2] - trace.points[1]
        assert abs(d1 @ Hm @ d2) <= 1e-8 * np.linalg.norm(Hm @ d1) * np.linalg.norm(d2) + 1e-12


def test_dfp_metric_becomes_inverse_hessian_but_literal_eq22_does_not():
    """With the DFP denominator p^T q, two exact steps on a quadratic give
    C_3 = H^-1 (so lambda = 1 is Newton's step when the metric is carried).
    Eq. 22 as printed (p^T p) still yields conjugate directions in 2-D
    (C q stays parallel to p) but not the inverse Hessian: the reason for
    the deviation documented in dfp.py."""
    Hm = np.array([[4.0, 1.0], [1.0, 0.5]])
    y0 = np.array([3.0, -7.0])
    line_min = _exact_line_min(Hm)

    def run(literal):
        y, g, C = y0.copy(), Hm @ y0, np.eye(2)
        for _ in range(2):
            d = dfp_direction(C, g)
            y_new = y + line_min(y, d) * d
            g_new = Hm @ y_new
            p, q = y_new - y, g_new - g
            if literal:
                Cq = C @ q
                C = C + np.outer(p, p) / (p @ p) - np.outer(Cq, Cq) / (q @ Cq)
            else:
                C, ok = dfp_update(C, p, q)
                assert ok
            y, g = y_new, g_new
        return y, C

    y, C = run(literal=False)
    np.testing.assert_allclose(y, 0.0, atol=1e-12)
    np.testing.assert_allclose(C, np.linalg.inv(Hm), rtol=1e-9)
    y_lit, C_lit = run(literal=True)
    np.testing.assert_allclose(y_lit, 0.0, atol=1e-12)
    assert np.linalg.norm(C_lit - np.linalg.inv(Hm)) > 0.1


# ------------------------------------------------------------- ask/tell: basics

def test_first_ask_is_the_start_point_and_states():
    opt = DFPOptimiser(Y0, BOX)
    assert opt.state is DFPState.PRE_INIT
    np.testing.assert_allclose(opt.ask(), Y0)
    np.testing.assert_allclose(opt.ask(), Y0)          # idempotent until tell
    assert opt.state is DFPState.GRADIENT
    opt.tell(quad(Y0))
    assert opt.n_measurements == 1
    assert opt.best_W == pytest.approx(quad(Y0))


def test_tell_without_ask_raises_and_nan_repeats_the_pattern():
    opt = DFPOptimiser(Y0, BOX)
    with pytest.raises(RuntimeError, match="without a preceding ask"):
        opt.tell(1.0)
    y = opt.ask()
    opt.tell(float("nan"))                               # misfire / lost acquisition
    assert opt.n_invalid == 1 and opt.n_measurements == 0
    np.testing.assert_array_equal(opt.ask(), y)


def test_reset_between_ask_and_tell_discards_the_stale_tell():
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 7)
    opt.ask()
    opt.reset((300 * US, 100 * US))
    opt.tell(123.0)                                      # belongs to the old pattern
    assert opt.n_stale == 1
    assert opt.state is DFPState.PRE_INIT
    np.testing.assert_allclose(opt.ask(), (300 * US, 100 * US))
    assert opt.iteration == 0 and math.isinf(opt.best_W)


def test_ask_tell_quadratic_first_pass_reaches_minimum():
    """Exact measurements, central differences (exact on a quadratic): the
    base point after the first pass (2 line minimisations) is the minimum."""
    opt = DFPOptimiser(Y0, BOX, DFPConfig(max_step=50.0))
    base_after_pass = None
    for _ in range(60):
        y = opt.ask()
        opt.tell(quad(y))
        if opt.passes == 1 and base_after_pass is None:
            base_after_pass = np.array(opt.snapshot().y_j)
        if opt.state is DFPState.CONVERGED:
            break
    assert base_after_pass is not None
    np.testing.assert_allclose(units(base_after_pass), units(Y_STAR), atol=1e-6)
    assert opt.state is DFPState.CONVERGED
    assert opt.iteration == 2 and opt.passes == 1
    assert opt.n_measurements <= 22           # 5 + 4 + 5 + 3 + 4 (+ hold)
    np.testing.assert_allclose(units(opt.best_y), units(Y_STAR), atol=1e-6)


@pytest.mark.parametrize("scheme, budget", [("central", 30), ("forward", 35)])
def test_ask_tell_quadratic_converges_with_default_step_bound(scheme, budget):
    opt = DFPOptimiser(Y0, BOX, DFPConfig(fd_scheme=scheme))
    n_conv = None
    for _ in range(200):
        y = opt.ask()
        opt.tell(quad(y))
        if n_conv is None and opt.state is DFPState.CONVERGED:
            n_conv = opt.n_measurements
    assert n_conv is not None and n_conv <= budget
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 0.05
    assert opt.best_W == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("weight, size, budget, W_tol, dist_tol",
                         [(2.0, 10.0, 100, 0.005, 0.5),     # start W = 11.6
                          (5.0, 5.0, 150, 0.05, 2.0)])      # start W = 305, narrow valley
def test_ask_tell_converges_on_curved_valley(weight, size, budget, W_tol, dist_tol):
    f = lambda y: banana(y, weight, size)
    opt = DFPOptimiser(Y0, BOX)
    n_conv = None
    for _ in range(300):
        y = opt.ask()
        opt.tell(f(y))
        if n_conv is None and opt.state is DFPState.CONVERGED:
            n_conv = opt.n_measurements
    assert n_conv is not None and n_conv <= budget
    assert f(opt.best_y) < 0.5 + W_tol
    assert np.linalg.norm(units(opt.best_y - (Y_STAR + size * UNIT))) < dist_tol


@pytest.mark.parametrize("seed", range(6))
def test_noisy_quadratic_converges_near_minimum(seed):
    rng = np.random.default_rng(seed)
    opt = drive(DFPOptimiser(Y0, BOX), quad, 150, rng=rng, sigma=0.02)
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 0.6        # < 6 us
    assert quad(opt.best_y) < 1.1
    assert opt.noise_estimate() > 0.0                               # learnt from the hold


def test_converged_optimiser_holds_and_rechecks_rarely():
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 40)
    assert opt.state is DFPState.CONVERGED
    asks = []
    for _ in range(600):
        y = opt.ask()
        asks.append(np.array_equal(y, opt.best_y))
        opt.tell(quad(y))
    off_best = len(asks) - sum(asks)
    assert off_best <= 4 * 5                  # back-off: a few 4-probe rechecks only
    assert opt.n_reinit == 0


def test_drift_of_held_energy_triggers_recheck_and_follows_the_minimum():
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 40)
    assert opt.state is DFPState.CONVERGED
    moved = Y_STAR + np.array([30 * US, -10 * US])
    drive(opt, lambda y: quad(y, y_star=moved), 80)
    assert np.linalg.norm(units(opt.best_y - moved)) < 0.1


# ---------------------------------------------------------- bounds and robustness

def test_start_outside_box_is_clipped_and_minimum_on_bound():
    box = PatternBounds((100 * US, 20 * US), (320 * US, 200 * US))  # t_p* = 350 us is outside
    opt = DFPOptimiser((50 * US, 500 * US), box)
    assert opt.n_clipped == 1
    np.testing.assert_allclose(opt.ask(), (100 * US, 200 * US))
    for _ in range(150):
        y = opt.ask()
        assert np.all(y >= np.array(box.lo)) and np.all(y <= np.array(box.hi))
        opt.tell(quad(y))
    assert opt.best_y[0] == pytest.approx(320 * US, abs=0.2 * US)
    # Constrained minimum on t_p = 320 us: dW/dt_b = 0.
    z = units(opt.best_y - Y_STAR)
    assert abs((H @ z)[1]) < 0.1


def test_each_line_search_step_is_bounded():
    cfg = DFPConfig(max_step=5.0)
    steep = lambda y: 1e3 * float(np.sum(np.abs(units(np.asarray(y) - Y_STAR)))) + 1.0
    rec = []
    drive(DFPOptimiser(Y0, BOX, cfg), steep, 80, record=rec)
    for y, state, y_j in rec:
        if state is DFPState.LINE_SEARCH:
            assert np.linalg.norm(units(y - np.array(y_j))) <= cfg.max_step * (1 + 1e-9)


def test_spiked_new_point_is_taken_back():
    opt = DFPOptimiser(Y0, BOX, DFPConfig(max_step=50.0))
    # Run until an unmeasured line-search result (parabola vertex) is asked
    # as a base point.
    for _ in range(50):
        snap = opt.snapshot()
        if (opt.iteration >= 1 and opt.state is DFPState.GRADIENT
                and snap.next_y == snap.y_j):
            break
        opt.tell(quad(opt.ask()))
    else:
        pytest.fail("no new base point asked")
    best_before = opt.best_y.copy()
    y = opt.ask()
    opt.tell(1000.0 * quad(y))                          # misfire on the new point
    assert opt.n_takebacks == 1
    np.testing.assert_array_equal(opt.ask(), best_before)
    drive(opt, quad, 60)
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 0.05


@pytest.mark.parametrize("at", [0, 3, 9, 15, 25, 60])
def test_dropout_reading_of_zero_does_not_stick(at):
    """A too-low reading (acquisition dropout, W = 0) makes a point look best
    for a while; re-measuring it (take-back, hold) corrects its energy."""
    opt = DFPOptimiser(Y0, BOX)
    for k in range(250):
        y = opt.ask()
        opt.tell(0.0 if k == at else quad(y))
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 0.1
    assert opt.best_W == pytest.approx(quad(opt.best_y), rel=1e-6)


def test_one_d_mode_changes_only_t_p():
    opt = DFPOptimiser(Y0, BOX, mode=SearchMode.ONE_D)
    rec, n_conv = [], None
    for _ in range(60):
        drive(opt, quad, 1, record=rec)
        if n_conv is None and opt.state is DFPState.CONVERGED:
            n_conv = opt.n_measurements
    assert {float(y[1]) for y, _, _ in rec} == {Y0[1]}
    assert opt.state is DFPState.CONVERGED
    assert n_conv is not None and n_conv <= 15
    # 1-D minimum with t_b fixed: dz_p = -H_pb/H_pp dz_b.
    dz_b = (Y0[1] - Y_STAR[1]) / UNIT
    assert units(opt.best_y - Y_STAR)[0] == pytest.approx(-H[0, 1] / H[0, 0] * dz_b, abs=0.02)


def test_switch_to_one_d_at_run_time_keeps_width():
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 40)
    t_b = float(opt.best_y[1])
    opt.set_mode(SearchMode.ONE_D)
    assert opt.mode is SearchMode.ONE_D
    moved = Y_STAR + np.array([20 * US, 0.0])
    rec = []
    drive(opt, lambda y: quad(y, y_star=moved), 60, record=rec)
    assert {float(y[1]) for y, _, _ in rec} == {t_b}
    assert opt.best_y[0] == pytest.approx(moved[0], abs=0.5 * US)


def test_set_bounds_clips_best_and_keeps_asks_inside():
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 40)
    small = PatternBounds((100 * US, 20 * US), (300 * US, 70 * US))
    opt.set_bounds(small)
    for _ in range(80):
        y = opt.ask()
        assert np.all(y >= np.array(small.lo)) and np.all(y <= np.array(small.hi))
        opt.tell(quad(y))
    assert opt.best_y[0] == pytest.approx(300 * US, abs=0.2 * US)


def test_snapshot_is_read_only_and_json_ready():
    opt = drive(DFPOptimiser(Y0, BOX), quad, 12)
    snap = opt.snapshot()
    with pytest.raises(AttributeError):
        snap.best_W = 0.0                                # frozen dataclass
    d = snap.as_dict()
    json.dumps(d)
    assert d["n_measurements"] == 12 and d["state"] in {s.value for s in DFPState}


# ------------------------------------------------------------- property tests

finite_noise = st.lists(st.floats(-0.2, 0.2), min_size=120, max_size=120)
spike_map = st.dictionaries(st.integers(0, 119), st.floats(3.0, 1e4), max_size=6)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(noise=finite_noise, spikes=spike_map,
       lo=st.tuples(st.floats(0, 300e-6), st.floats(0, 100e-6)),
       width=st.tuples(st.floats(0, 500e-6), st.floats(0, 200e-6)),
       y0=st.tuples(st.floats(-1e-3, 2e-3), st.floats(-1e-3, 1e-3)),
       scheme=st.sampled_from(["central", "forward"]))
def test_property_asks_never_leave_the_box(noise, spikes, lo, width, y0, scheme):
    box = PatternBounds(lo, (lo[0] + width[0], lo[1] + width[1]))
    opt = DFPOptimiser(y0, box, DFPConfig(fd_scheme=scheme))
    lo_a, hi_a = np.array(box.lo), np.array(box.hi)
    for k, e in enumerate(noise):
        y = opt.ask()
        assert np.all(y >= lo_a) and np.all(y <= hi_a), (k, y, box)
        w = quad(y) * (1.0 + e) * spikes.get(k, 1.0)
        opt.tell(w)
        assert np.all(opt.best_y >= lo_a) and np.all(opt.best_y <= hi_a)


@settings(max_examples=40, deadline=None)
@given(at=st.integers(0, 150), factor=st.floats(3.5, 1e5))
def test_property_single_spike_does_not_move_a_converged_best(at, factor):
    """After convergence one spike (misfire) anywhere in the next cycles -
    hold, recheck probes, line search - never moves the best pattern."""
    opt = drive(DFPOptimiser(Y0, BOX), quad, 40)
    assert opt.state is DFPState.CONVERGED
    best = opt.best_y.copy()
    drive(opt, quad, 200, spikes={at: factor})
    np.testing.assert_allclose(units(opt.best_y), units(best), atol=0.05)
    assert opt.state is DFPState.CONVERGED


@settings(max_examples=30, deadline=None)
@given(at=st.integers(0, 40), factor=st.floats(3.5, 1e5))
def test_property_single_spike_during_search_costs_little(at, factor):
    """One spike during the search does not throw the pattern: every asked
    point stays within a few max_steps of the best one, and the search still
    ends at the minimum."""
    cfg = DFPConfig()
    opt = DFPOptimiser(Y0, BOX, cfg)
    rec = []
    for k in range(150):
        best = opt.best_y.copy()
        y = opt.ask()
        if k > 0:
            rec.append(np.linalg.norm(units(y - best)))
        opt.tell(quad(y) * (factor if k == at else 1.0))
    assert max(rec) <= 2.5 * cfg.max_step
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 0.1


@pytest.mark.parametrize("cycles", [3, 7, 60])      # in the gradient, the line search, the hold
def test_translate_keeps_the_absolute_patterns(cycles):
    """When the caller's origin moves by delta (the table under the offsets
    learnt a new base value), translate(-) keeps every absolute pattern: the
    run continues exactly as an untranslated twin, shifted by delta."""
    delta = np.array([12 * US, -30 * US])
    a = DFPOptimiser(Y0, BOX)
    b = DFPOptimiser(Y0, BOX)
    for _ in range(cycles):
        a.tell(quad(a.ask()))
        b.tell(quad(b.ask()))
    shifted = PatternBounds(tuple(np.asarray(BOX.lo) - delta), tuple(np.asarray(BOX.hi) - delta))
    b.translate(delta, shifted)
    assert b.state is a.state
    for _ in range(30):
        ya, yb = a.ask(), b.ask()
        assert yb + delta == pytest.approx(ya, abs=1e-12)
        a.tell(quad(ya))
        b.tell(quad(yb + delta))
    assert b.best_y + delta == pytest.approx(a.best_y, abs=1e-12)


# ---------------------------------------------------------- cheap probing

@pytest.mark.parametrize("sigma, expected", [(0.5, (1.0, math.sqrt(2.0))), (0.02, (0.5, 0.5))])
def test_fd_step_follows_curvature_and_noise(sigma, expected):
    """h = 2 sqrt(sigma / W''): on the bowl (W'' = 2, 1 per unit^2) with a
    known noise the steps after the first central gradient are exactly
    that, within the range 0.5-2x fd_step."""
    opt = DFPOptimiser(Y0, BOX, DFPConfig(noise_sigma=sigma))
    assert opt.snapshot().fd_step == (1.0, 1.0)
    for _ in range(5):                        # base point + four probes
        opt.tell(quad(opt.ask()))
    assert opt.snapshot().fd_step == pytest.approx(expected, rel=1e-6)
    steps = DFPOptimiser(Y0, BOX, DFPConfig(noise_sigma=sigma, fd_adaptive=False))
    for _ in range(5):
        steps.tell(quad(steps.ask()))
    assert steps.snapshot().fd_step == (1.0, 1.0)


def test_cusum_hold_never_probes_without_a_change_and_rechecks_after_one():
    rng = np.random.default_rng(3)
    opt = DFPOptimiser(Y0, BOX)
    drive(opt, quad, 40)
    assert opt.state is DFPState.CONVERGED
    best = opt.best_y.copy()
    for _ in range(300):                      # noisy but unchanged: no probe at all
        y = opt.ask()
        assert np.array_equal(y, best)
        opt.tell(quad(y) * (1 + 0.05 * rng.standard_normal()))
    periodic = DFPOptimiser(Y0, BOX, DFPConfig(hold_detection="periodic"))
    drive(periodic, quad, 340)
    assert periodic.n_measurements == 340
    for _ in range(3):                        # the level rises 2x: a recheck within 3
        opt.tell(2.0 * quad(opt.ask()))
    assert opt.state is DFPState.RECHECK


# ---------------------------------------------------------- the incumbent and the cliff side

def _probe_cycle(opt, W, n):
    """n cycles of W, returning the asked points."""
    asks = []
    for _ in range(n):
        y = opt.ask()
        asks.append(y.copy())
        opt.tell(W(y))
    return asks


def test_outlying_base_reading_is_measured_again_before_the_line_search():
    """A base reading far above all its probes (the first event after an
    operating-point change) is measured once more; the gradient then comes
    from the second reading and the first trial stays a short step."""
    opt = DFPOptimiser(Y0, BOX)
    y = opt.ask()
    opt.tell(100.0 * quad(y))                 # the spiked base
    _probe_cycle(opt, quad, 4)                # four central probes
    assert np.array_equal(opt.ask(), np.asarray(Y0))          # the base again
    assert opt.state is DFPState.GRADIENT
    opt.tell(quad(opt.ask()))
    assert opt.state is DFPState.LINE_SEARCH
    g = np.array([H @ units(np.asarray(Y0) - Y_STAR)])[0]     # exact gradient [W/unit]
    assert np.array(opt.snapshot().grad) == pytest.approx(g, rel=1e-6)
    trial = units(opt.ask() - np.asarray(Y0))
    assert np.linalg.norm(trial) <= DFPConfig().initial_step + 1e-9
    assert opt.best_W == pytest.approx(quad(Y0))             # not smoothed with the spike


def test_start_pattern_is_the_incumbent_on_a_flat_noisy_objective():
    """Where moving gains nothing (flat, 10 % noise) a move away from the
    start is accepted only beyond the noise margin: the optimiser, searching
    all the same (no gradient test on the noise: ``noise_sigmas=0``), ends
    holding the start pattern in (nearly) every run; without the margin a
    lucky trial wins in every run. 16 seeded runs each."""
    def kept(config, seed):
        opt = DFPOptimiser(Y0, BOX, config)
        rng = np.random.default_rng(seed)
        _probe_cycle(opt, lambda y: 1.0 + 0.1 * rng.standard_normal(), 80)
        assert opt.iteration >= 1                              # it did search
        return np.array_equal(opt.best_y, np.asarray(Y0))
    searching = DFPConfig(noise_rel=0.3, noise_sigmas=0.0)
    assert sum(kept(replace(searching, accept_sigmas=1.0), s) for s in range(16)) >= 14
    assert sum(kept(searching, s) for s in range(16)) <= 2


def test_incumbent_margin_still_follows_a_real_gradient():
    """The margin blocks noise, not a minimum 15 units away (a 5 % noise
    prior on a 2 % noise)."""
    rng = np.random.default_rng(5)
    opt = drive(DFPOptimiser(Y0, BOX, DFPConfig(noise_rel=0.05, accept_sigmas=1.0)), quad,
                150, rng=rng, sigma=0.02)
    assert quad(opt.best_y) < 1.5
    assert np.linalg.norm(units(opt.best_y - Y_STAR)) < 1.5


def test_cliff_side_probes_and_steps_are_shortened():
    """``fd_up_fraction`` shortens the + probe of t_p (the three-point
    gradient stays exact on a quadratic); ``up_fraction`` bounds every line
    step's + t_p component, and the search still reaches the minimum."""
    cfg = DFPConfig(fd_up_fraction=(0.5, 1.0), up_fraction=(0.25, 1.0), max_step=4.0)
    opt = DFPOptimiser(Y0, BOX, cfg)
    asks = _probe_cycle(opt, quad, 5)
    offsets = [units(a - np.asarray(Y0)) for a in asks[1:]]
    # the shortened (+) probe comes last
    assert offsets[0] == pytest.approx([-1.0, 0.0]) and offsets[1] == pytest.approx([0.5, 0.0])
    assert offsets[2] == pytest.approx([0.0, 1.0]) and offsets[3] == pytest.approx([0.0, -1.0])
    g = H @ units(np.asarray(Y0) - Y_STAR)
    assert np.array(opt.snapshot().grad) == pytest.approx(g, rel=1e-6)
    record = []
    drive(opt, quad, 200, record=record)
    bases = [np.asarray(y_j) for _, _, y_j in record]
    steps = [units(b - a)[0] for a, b in zip(bases, bases[1:]) if not np.array_equal(a, b)]
    assert steps and max(steps) <= 0.25 * 4.0 + 1e-9
    assert quad(opt.best_y) < 1.01


def test_hold_offset_applies_once_per_search_that_moved():
    """A search that moved holds ``hold_offset`` from its best measured
    point (the safe side of a cliff); searching again from the held point
    ends at the same held point (no walk of one offset per convergence)."""
    cfg = DFPConfig(noise_rel=0.05, hold_confirm=False)    # a noisy landscape's tuning
    plain = drive(DFPOptimiser(Y0, BOX, cfg), quad, 60)
    opt = drive(DFPOptimiser(Y0, BOX, replace(cfg, hold_offset=(-0.3, 0.0))), quad, 60)
    assert plain.state is DFPState.CONVERGED and opt.state is DFPState.CONVERGED
    held = units(opt.ask())
    assert held == pytest.approx(units(plain.best_y) + [-0.3, 0.0], abs=1e-9)
    for _ in range(3):
        opt.reset(opt.best_y)                 # search again from the held point
        drive(opt, quad, 40)
        assert opt.state is DFPState.CONVERGED
        again = units(opt.ask())
        assert abs(again[0] - held[0]) < 0.15            # a walk moves t_p by -0.3 each time
        assert np.linalg.norm(again - held) < 0.3


def _cliff_slope(slope):
    """A landscape falling by ``slope`` per unit of later t_p from Y0, flat
    in t_b, with a cliff (W x100) beyond +0.75 units."""
    def W(y):
        u = units(np.asarray(y) - np.asarray(Y0))[0]
        return 100.0 if u > 0.75 else 1.0 - slope * u
    return W


#: A cliff on the + t_p side: + probe 0.5 units, + step <= 0.5 units, FD
#: steps <= 1 unit (as in the channel), the 15 % noise prior, and a search
#: that runs on any gradient (noise_sigmas 0).
CLIFF_CFG = DFPConfig(fd_up_fraction=(0.5, 1.0), up_fraction=(0.25, 1.0), max_step=2.0,
                      fd_step_range=(0.5, 1.0),
                      noise_rel=0.15, accept_sigmas=1.0, noise_sigmas=0.0, hold_confirm=False)


@pytest.mark.parametrize("reach_from_best, hits", [(False, True), (True, False)])
def test_cliff_side_probe_is_measured_from_the_incumbent(reach_from_best, hits):
    """A step toward the cliff that gains less than the noise moves the base
    but not the incumbent; measured from the base, the next + probe lands on
    the cliff (twice: a spiked probe is read again); with
    ``cliff_reach_from_best`` no later probe or step passes the incumbent
    plus its short reach."""
    cfg = replace(CLIFF_CFG, cliff_reach_from_best=reach_from_best)
    opt, W, record = DFPOptimiser(Y0, BOX, cfg), _cliff_slope(0.05), []
    drive(opt, W, 30, record=record)
    later = [units(y - np.asarray(Y0))[0] for y, _, _ in record]
    assert max(later) >= 0.5 - 1e-9                    # it did step toward the cliff
    assert np.array_equal(opt.best_y, np.asarray(Y0))  # gains below the noise: kept the start
    assert any(W(y) > 10.0 for y, _, _ in record) is hits
    if reach_from_best:
        assert max(later) <= 0.5 + 1e-9


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_move_toward_the_cliff_needs_the_stricter_margin(direction):
    """A trial that reads 2 noise sigmas below the start becomes the best
    with the margin of 1 sigma; with ``cliff_accept_sigmas`` 2.5 only when
    it lies on the early (safe) side, not on the cliff side."""
    slope = direction * 0.6                             # 0.5 unit: 0.3 = 2 sigma of 0.15

    def W(y):
        u = units(np.asarray(y) - np.asarray(Y0))[0]
        return max(1.0 - slope * u, 0.7)                # no further gain beyond 2 sigma
    for strict in (None, 2.5):
        opt = drive(DFPOptimiser(Y0, BOX, replace(CLIFF_CFG, cliff_accept_sigmas=strict)), W, 12)
        moved = not np.array_equal(opt.best_y, np.asarray(Y0))
        assert moved is (strict is None or direction < 0), (strict, direction)
