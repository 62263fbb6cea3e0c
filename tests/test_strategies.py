"""Search strategies behind one calling convention: registry, protocol,
convergence on a noisy bowl, and the safety property for every strategy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_emulator.controller.dfp import DFPSnapshot, DFPState, PatternBounds, SearchMode
from ecu_emulator.controller.strategies import (STRATEGIES, LevelMonitor, make_strategy,
                                                strategy_config)
from ecu_emulator.ecu import Ecu, EcuConfig
from ecu_emulator.ecu_types import ReinitReason

from test_channel import LIMITS

NAMES = sorted(STRATEGIES)
BOX = PatternBounds((-40e-6, -120e-6), (40e-6, 120e-6))
SCALE = dict(scale_s=(5e-6, 15e-6), initial_step=1.0, max_step=3.0)


def bowl(y, opt, rng, noise=0.1):
    d = (np.asarray(y) - opt) / np.array([10e-6, 40e-6])
    return 1e-5 * (1.0 + float(d @ d)) * (1.0 + noise * rng.standard_normal())


def test_registry_names_and_unknown_name():
    assert set(NAMES) >= {"dfp", "bayes", "nelder_mead", "spsa"}
    with pytest.raises(ValueError, match="unknown strategy 'newton'"):
        make_strategy("newton", (0.0, 0.0), BOX)
    with pytest.raises(ValueError, match="not a common strategy field"):
        strategy_config("spsa", fd_step=2.0)


@pytest.mark.parametrize("name", NAMES)
def test_same_constructor_arguments_and_snapshot(name):
    s = make_strategy(name, (1e-5, 2e-5), BOX, noise=3e-6, **SCALE)
    assert s.config.noise_sigma == 3e-6 and s.config.scale_s == (5e-6, 15e-6)
    assert s.state is DFPState.PRE_INIT
    y = s.ask()
    # the start itself, or (SPSA) one perturbation of initial_step around it
    assert np.all(np.abs(y - (1e-5, 2e-5)) <= np.array([5e-6, 15e-6]) * (1 + 1e-9))
    assert np.array_equal(s.ask(), y)          # asking again gives the same pattern
    s.tell(2e-5)
    snap = s.snapshot()
    assert isinstance(snap, DFPSnapshot) and snap.n_measurements == 1
    assert snap.best_W == 2e-5 and snap.as_dict()["state"] in {e.value for e in DFPState}
    with pytest.raises(RuntimeError):
        s.tell(1e-5)                           # tell without ask


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_energy_asks_the_same_pattern_again(name):
    s = make_strategy(name, (0.0, 0.0), BOX, **SCALE)
    s.ask()
    s.tell(1e-5)
    y = s.ask()
    s.tell(math.nan)
    assert np.array_equal(s.ask(), y) and s.snapshot().n_invalid == 1


@pytest.mark.parametrize("name", NAMES)
def test_finds_a_noisy_bowl_and_holds(name):
    """Within 60 cycles every strategy converges and holds a pattern whose
    expected energy is within 1.5x of the minimum (start: 3.4x),
    given the noise level (the constructor's ``noise``)."""
    rng = np.random.default_rng(1)
    opt = np.array([12e-6, -40e-6])
    s = make_strategy(name, (0.0, 0.0), BOX, noise=1e-6, **SCALE)
    for _ in range(60):
        y = s.ask()
        s.tell(bowl(y, opt, rng))
    assert s.n_converged >= 1
    assert bowl(s.best_y, opt, rng, noise=0.0) < 1.5e-5


@pytest.mark.parametrize("name", [n for n in NAMES if n != "dfp"])
def test_peer_hold_restarts_on_a_level_change_and_translate_keeps_patterns(name):
    rng = np.random.default_rng(2)
    opt = np.array([0.0, 0.0])
    s = make_strategy(name, (0.0, 0.0), BOX, **SCALE)
    for _ in range(60):
        s.tell(bowl(s.ask(), opt, rng))
    assert s.state is DFPState.CONVERGED
    held = s.ask()
    s.translate((5e-6, 0.0), PatternBounds((-45e-6, -120e-6), (35e-6, 120e-6)))
    assert np.allclose(s.ask(), held - np.array([5e-6, 0.0]))
    reinit = s.n_reinit
    for _ in range(3):                          # the plant moved: 3x the level
        s.tell(3.0 * bowl(s.ask(), opt, rng))
    assert s.n_reinit == reinit + 1 and s.state is DFPState.RECHECK


def test_level_monitor_ignores_one_spike_and_sees_a_step():
    m = LevelMonitor()
    rng = np.random.default_rng(0)
    for _ in range(4):
        assert not m.update(1e-5 * (1 + 0.05 * rng.standard_normal()))
    assert not m.update(1e-3)                  # a single spike
    assert not any(m.update(1e-5) for _ in range(20))
    hits = [m.update(1.6e-5) for _ in range(3)]
    assert hits == [False, False, True]


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(box=st.tuples(st.floats(1e-6, 60e-6), st.floats(0.0, 150e-6)),
       start=st.tuples(st.floats(-1e-4, 1e-4), st.floats(-3e-4, 3e-4)),
       energies=st.lists(st.one_of(st.floats(1e-7, 1e-3), st.floats(0.0, 1.0),
                                   st.just(math.nan), st.just(math.inf)),
                         min_size=10, max_size=50),
       seed=st.integers(0, 2**16))
def test_strategy_never_asks_outside_its_bounds(name, box, start, energies, seed):
    """Whatever it is told (noise, spikes, misfires, box changes), every
    pattern a strategy asks lies inside its current bounds."""
    rng = np.random.default_rng(seed)
    b = PatternBounds((-box[0], -box[1]), (box[0], box[1]))
    s = make_strategy(name, start, b, **SCALE)
    for w in energies:
        y = s.ask()
        assert np.all(y >= np.asarray(b.lo)) and np.all(y <= np.asarray(b.hi))
        s.tell(w * (1 + 0.3 * rng.standard_normal()) if math.isfinite(w) else w)
        if rng.uniform() < 0.1:
            shrink = rng.uniform(0.2, 1.0)
            b = PatternBounds(tuple(v * shrink for v in b.lo), tuple(v * shrink for v in b.hi))
            s.set_bounds(b)
        if rng.uniform() < 0.05:
            s.set_mode(SearchMode.ONE_D if s.mode is SearchMode.TWO_D else SearchMode.TWO_D)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(energies=st.lists(st.one_of(st.floats(1e-7, 1e-3), st.floats(0.0, 0.5),
                                   st.just(math.nan)), min_size=20, max_size=60),
       seed=st.integers(0, 2**16))
def test_controller_patterns_stay_inside_the_safe_limits(name, energies, seed):
    """The existing safety property, for every strategy: every pattern a
    cylinder's controller fires is inside the SafeLimits, under random
    noise, spikes, misfires and reinitialisations."""
    from test_channel import controller_with
    rng = np.random.default_rng(seed)
    c = controller_with(strategy=name)
    for w in energies:
        p = c.next_pattern()
        assert LIMITS.contains(p)
        c.tell_energies(w * rng.uniform(0.5, 2.0), w * rng.uniform(0.1, 10.0))
        if rng.uniform() < 0.05:
            c.reinit(ReinitReason.BENCH_REQUEST)


def test_ecu_and_cli_select_a_strategy_by_name():
    from ecu_emulator.cli import build_parser
    ecu = Ecu(EcuConfig(n_cylinders=1, firing_order=(1,)), strategy="nelder_mead")
    assert type(ecu.controller(1).optimiser("opening")).__name__ == "NelderMeadStrategy"
    with pytest.raises(ValueError, match="unknown strategy"):
        Ecu(EcuConfig(n_cylinders=1, firing_order=(1,)), strategy="newton")
    ns = build_parser().parse_args(["--strategy", "bayes"])
    assert ns.strategy == "bayes"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--strategy", "newton"])


def test_ecu_switches_strategy_at_run_time_per_cylinder_and_stop():
    ecu = Ecu(EcuConfig(n_cylinders=2, firing_order=(1, 2)))
    for _ in range(6):
        ecu.step()
    ctrl = ecu.controller
    assert ecu.strategy == "dfp"
    ecu.set_strategy("spsa", cylinder=2, stop="closing")
    assert ecu.strategy == "mixed"
    new = ctrl(2).optimiser("closing")
    assert type(new).__name__ == "SPSAStrategy" and ctrl(2).strategy("closing") == "spsa"
    assert type(ctrl(2).optimiser("opening")).__name__ == "DFPOptimiser"
    # started from the table as a reinitialisation: offset 0, reason bench_request
    assert np.allclose(new.best_y, 0.0) and new.iteration == 0
    assert ctrl(2).reinit_reason("closing") is ReinitReason.BENCH_REQUEST
    assert ctrl(2).reinit_reason("opening") is not ReinitReason.BENCH_REQUEST
    for _ in range(4):
        ecu.step()
    assert ctrl(2).optimiser("closing") is new and new.n_measurements >= 4   # it runs
    # unknown names and stops change nothing; the safe state refuses
    for bad in ({"strategy": "newton"}, {"strategy": "bayes", "stop": "seat"},
                {"strategy": "bayes", "cylinder": 3}):
        with pytest.raises(ValueError):
            ecu.set_strategy(**bad)
    assert ecu.strategy == "mixed" and ctrl(2).optimiser("closing") is new
    ecu.enter_safe_state("test")
    with pytest.raises(RuntimeError, match="safe state"):
        ecu.set_strategy("bayes")
    ecu.leave_safe_state()
    for name in STRATEGIES:
        ecu.set_strategy(name)
        assert ecu.strategy == name
        assert {ctrl(c).strategy(s) for c in (1, 2) for s in ("opening", "closing")} == {name}


def test_slow_libraries_load_in_the_background_and_only_when_asked():
    """A fresh process: importing the strategies (and the ECU) does not import
    scikit-learn; ``libraries_ready("bayes")`` is False at first and starts the
    import on another thread, True once it has ended; DFP is ready at once."""
    import subprocess
    import sys
    probe = (
        "import sys, threading\n"
        "from ecu_emulator.ecu import Ecu\n"
        "from ecu_emulator.controller.strategies import libraries_ready\n"
        "assert 'sklearn' not in sys.modules, 'imported before it was asked for'\n"
        "assert libraries_ready('dfp')\n"
        "assert not libraries_ready('bayes')\n"
        "loader = next(t for t in threading.enumerate() if t.name == 'import-bayes')\n"
        "loader.join(120)\n"
        "assert libraries_ready('bayes')\n"
        "assert 'sklearn.gaussian_process.kernels' in sys.modules\n"
        "print('ok')\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
