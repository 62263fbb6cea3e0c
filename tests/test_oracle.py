"""The benchmarks' oracle W_best (ecu_emulator.studies.metrics) is a true lower bound.

A lower bound that flatters nobody: no pattern a strategy settles on costs
less on average than W_best, and W_best is what its own pattern costs on
average (else every ratio to it is off). "On average" is over the ECU's
rail-pressure ripple, here an independent 161-point rule on the normal
density, not the oracle's own quadrature.
"""

from __future__ import annotations

import numpy as np
import pytest

from ecu_emulator.controller.calibration import SearchSpace
from ecu_emulator.ecu import Ecu, EcuConfig, ThermalModel
from ecu_emulator.ecu_types import PulsePatternUs
from ecu_emulator.plant import OperatingPoint, simulate_batch
from ecu_emulator.studies.metrics import (QUICK_ORACLE, PolishedSearch, best_achievable,
                                          below_best, expected_energy)

pytestmark = pytest.mark.slow

STOPS = ("opening", "closing")
#: The noise-free tolerance: the oracle's seven-point rule against the
#: 161-point one (about 1 % near the optimum) plus its resolution.
TOL = 0.03


@pytest.fixture(scope="module")
def settled_run():
    """A scattered injector (one-cylinder ECU, seed 5) after 40 closed-loop
    cycles at the default point: its plant, operating point, brake-free
    pattern, the settled pattern per stop (median of the last 5) and the
    last 5 true energies."""
    ecu = Ecu(EcuConfig(n_cylinders=1, firing_order=(1,),
                        thermal=ThermalModel(mode="ramp", ramp_K_per_s=8.0)), seed=5)
    reports = [ecu.step().cylinders[0] for _ in range(40)][-5:]
    pats = {"opening": np.median([(r.pattern.t_p_o_us, r.pattern.t_b_o_us) for r in reports], 0),
            "closing": np.median([(r.pattern.t_p_c_us, r.pattern.t_b_c_us) for r in reports], 0)}
    meas = {"opening": [r.w_open_true for r in reports], "closing": [r.w_close_true for r in reports]}
    return (ecu.plants[0], ecu.true_operating_point(1),
            ecu.drive_pattern(PulsePatternUs(0.0, 0.0, 0.0, 0.0)), pats, meas,
            ecu.config.gas_ripple_rel)


def dense_expectation(plant, op, pattern, stop, y_us, rel) -> float:
    """E[W] over a normal ripple of RMS ``rel`` (161 pressures within
    +-4 RMS, trapezoid on the density)."""
    eps = np.linspace(-4 * rel, 4 * rel, 161)
    q = np.exp(-0.5 * (eps / rel) ** 2)
    q /= q.sum()
    t_p, t_b = (float(v) * 1e-6 for v in y_us)
    pat = (pattern.with_brakes(t_p, t_b, None, None) if stop == "opening"
           else pattern.with_brakes(None, None, t_p, t_b))
    ops = [OperatingPoint(op.u_supply_V, op.p_gas_bar * (1 + e), op.coil_temp_C) for e in eps]
    traces = simulate_batch([plant] * len(eps), ops, [pat] * len(eps))
    w = np.array([tr.bouncing_energy("pole" if stop == "opening" else "seat") for tr in traces])
    return float(q @ w)


def bound_errors(best, run) -> list[str]:
    """Where ``best`` fails as a true lower bound of the settled run."""
    plant, op, pattern, pats, _, rel = run
    errors = []
    for stop in STOPS:
        own = dense_expectation(plant, op, pattern, stop, best.y_best_us[stop], rel)
        held = dense_expectation(plant, op, pattern, stop, pats[stop], rel)
        w = best.w_best[stop]
        if w > held * (1 + TOL):
            errors.append(f"{stop}: W_best {w:.3e} above the settled pattern's {held:.3e}")
        if w < own * (1 - TOL):
            errors.append(f"{stop}: W_best {w:.3e} below its own pattern's {own:.3e}")
    return errors


def test_polished_oracle_is_a_true_lower_bound_of_a_settled_run(settled_run):
    """Polished from the settled pattern (as the benchmarks do), the oracle
    is neither above what the strategy holds nor below what its own pattern
    costs, and it reports its resolution (the final simplex, < 1 us here)."""
    plant, op, pattern, pats, meas, rel = settled_run
    starts = {s: [tuple(pats[s])] for s in STOPS}
    best = best_achievable(plant, op, pattern, QUICK_ORACLE, rel, starts_us=starts)
    assert bound_errors(best, settled_run) == []
    for stop in STOPS:
        assert 0.0 < best.resolution_us[stop] <= 1.0
        mean, sd = expected_energy(plant, op, pattern, stop, [pats[stop]], rel)
        flags = below_best(best.w_best[stop], float(mean[0]), TOL, meas[stop], float(sd[0]))
        assert flags == {"noise_free": False, "measured": False}


def test_the_earlier_three_point_grid_is_not_a_true_lower_bound(settled_run):
    """The oracle before issue 13 (20 / 5 / 1 us grids of the three-point
    ripple rule) places its optimum where three points understate the
    expectation next to the cliff: its W_best is below what its own
    pattern costs by more than the tolerance (so the benchmarks' ratios
    flattered the controllers' settled energies against it)."""
    plant, op, pattern, _, _, rel = settled_run
    best = best_achievable(plant, op, pattern, SearchSpace(), rel)
    errors = bound_errors(best, settled_run)
    assert any("below its own pattern" in e for e in errors), errors


def test_polish_is_never_worse_than_its_starts(settled_run):
    """From a start pattern, Nelder-Mead on the expectation ends at or below
    the start's own expected energy (the polish cannot lose a settled
    pattern's energy)."""
    plant, op, pattern, pats, _, rel = settled_run
    space = PolishedSearch(locate=QUICK_ORACLE.locate, grid_half_s=0.0, n_starts=1,
                           xatol_s=1e-6, fatol_rel=1e-3, max_evals=40)
    best = best_achievable(plant, op, pattern, space, rel,
                           starts_us={s: [tuple(pats[s])] for s in STOPS})
    for stop in STOPS:
        start = expected_energy(plant, op, pattern, stop, [pats[stop]], rel)[0][0]
        assert best.w_best[stop] <= start * (1 + 1e-9)
