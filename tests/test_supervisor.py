"""Fuzzy supervisor: when do the optimisers re-initialise, and why."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from ecu_emulator.controller.supervisor import (Decision, FuzzySupervisor, Ruspini3,
                                                SupervisorConfig, SupervisorInput, Variable,
                                                trapezoid)


def op(u=13.5, p=8.0, T_C=20.0, n=None):
    return SupervisorInput.from_celsius(u, p, T_C, n)


def started(n_channels=1, **kw):
    sup = FuzzySupervisor(SupervisorConfig(**kw), n_channels=n_channels)
    for c in range(n_channels):
        d = sup.update(op(), channel=c)
        assert d.reinit and d.reason == "startup"
    return sup


# ------------------------------------------------------------- memberships

def test_trapezoid_and_triangle_shapes():
    assert trapezoid(0.5, 0, 1, 2, 3) == pytest.approx(0.5)
    assert trapezoid(1.5, 0, 1, 2, 3) == 1.0
    assert trapezoid(2.75, 0, 1, 2, 3) == pytest.approx(0.25)
    assert trapezoid(-1, 0, 1, 2, 3) == 0.0 and trapezoid(4, 0, 1, 2, 3) == 0.0
    assert trapezoid(1.0, 0, 1, 1, 2) == 1.0                        # triangle peak
    assert trapezoid(1e9, 1, 2, math.inf, math.inf) == 1.0          # right shoulder
    assert trapezoid(-1e9, -math.inf, -math.inf, 1, 2) == 1.0       # left shoulder


def test_ruspini_partition_sums_to_one():
    t = Ruspini3(0.5, 1.0, 2.0)
    for x in np.linspace(0, 5, 101):
        assert t.small(x) + t.medium(x) + t.large(x) == pytest.approx(1.0)
    assert t.small(0.4) == 1.0 and t.medium(1.0) == 1.0 and t.large(2.5) == 1.0
    with pytest.raises(ValueError):
        Ruspini3(1.0, 1.0, 2.0)


def test_inference_rules():
    sup = FuzzySupervisor()
    V = Variable
    zero = {v: 0.0 for v in V}
    deg, dom, (k, w, r) = sup.evaluate(zero)
    assert deg == 0.0 and dom == "none" and k == 1.0
    # One MEDIUM input alone: WATCH only (0.4) -> keep.
    deg, dom, _ = sup.evaluate({**zero, V.SUPPLY_VOLTAGE: 1.0})
    assert deg == pytest.approx(0.4) and dom == "supply_voltage"
    # |dU| MEDIUM AND |dT| MEDIUM -> reinit.
    deg, dom, (k, w, r) = sup.evaluate({**zero, V.SUPPLY_VOLTAGE: 1.0, V.COIL_TEMPERATURE: 15.0})
    assert r == 1.0 and deg == pytest.approx(0.7) and deg > sup.config.threshold
    # One LARGE input -> reinit with that variable dominant.
    deg, dom, _ = sup.evaluate({**zero, V.GAS_PRESSURE: -1.3})
    assert deg == pytest.approx(1.0) and dom == "gas_pressure"
    # Monotone in a single input.
    degs = [sup.evaluate({**zero, V.COIL_TEMPERATURE: x})[0] for x in np.linspace(0, 40, 81)]
    assert all(b >= a - 1e-12 for a, b in zip(degs, degs[1:]))


# ------------------------------------------------------------------ update

def test_no_reinit_for_pressure_and_voltage_ripple():
    sup = started()
    rng = np.random.default_rng(3)
    for k in range(500):
        p = 8.0 * (1.0 + 0.02 * math.sin(0.37 * k))                  # +-2 % rail ripple
        u = 13.5 + 0.2 * rng.uniform(-1, 1)                         # net ripple
        d = sup.update(op(u=u, p=p, T_C=20.0 + 1.0 * rng.uniform(-1, 1)))
        assert not d.reinit, d
        assert d.reason == "none"
    assert len(sup.reinit_log) == 1                                   # the startup one


def test_ripple_around_an_offset_reference_still_keeps():
    """Reference taken at a ripple crest: the delta reaches 4 % of 8 bar."""
    sup = FuzzySupervisor()
    sup.update(op(p=8.16))
    for k in range(100):
        assert not sup.update(op(p=8.0 + 0.16 * math.cos(0.5 * k))).reinit


def test_supply_step_13_5_to_10_V():
    sup = started()
    d = sup.update(op(u=10.0))
    assert d.reinit and d.reason == "supply_voltage" and d.dominant == "supply_voltage"
    assert d.du_V == pytest.approx(-3.5) and d.degree == pytest.approx(1.0)
    # The reference moved: staying at 10 V keeps.
    assert sup.reference().u_supply_V == pytest.approx(10.0)
    assert not sup.update(op(u=10.0)).reinit


def test_gas_pressure_step_8_to_9_3_bar():
    sup = started()
    d = sup.update(op(p=9.3))
    assert d.reinit and d.reason == "gas_pressure"
    assert d.dp_bar == pytest.approx(1.3)


def test_warm_up_20_to_100_C_accumulates_and_reinitialises():
    sup = started()
    reinits = []
    for T in np.linspace(20.0, 100.0, 801):                  # 0.1 K per cycle
        d = sup.update(op(T_C=float(T)))
        if d.reinit:
            reinits.append(d)
    assert reinits, "no reinitialisation during an 80 K warm-up"
    assert all(d.reason == "coil_temperature" for d in reinits)
    # Each one after an accumulated change of ~17.5 K, not per-cycle steps.
    for d in reinits:
        assert 15.0 < d.dT_K < 20.0
        assert d.cycles_since_reinit > 100
    assert 3 <= len(reinits) <= 5


def test_combined_medium_changes_reinitialise_with_the_stronger_reason():
    sup = started()
    d = sup.update(op(u=12.5, T_C=38.0))                 # dU = -1 V, dT = 18 K (both MEDIUM)
    assert d.reinit and d.reason == "coil_temperature"
    assert d.strengths[2] > 0.5


def test_engine_speed_is_optional_and_supervised_when_given():
    sup = FuzzySupervisor()
    sup.update(op(n=2000))
    assert not sup.update(op(n=2100)).reinit
    d = sup.update(op(n=4000))
    assert d.reinit and d.reason == "engine_speed" and d.dn_rpm == pytest.approx(2000)
    # Without a speed in the sample the variable is ignored.
    assert not sup.update(op()).reinit


def test_channels_are_independent():
    sup = started(n_channels=4)
    d_hot = sup.update(op(T_C=60.0), channel=2)
    assert d_hot.reinit and d_hot.channel == 2
    for c in (0, 1, 3):
        assert not sup.update(op(T_C=22.0), channel=c).reinit
    assert sup.reference(2).coil_temp_K == pytest.approx(333.15)
    assert sup.reference(0).coil_temp_K == pytest.approx(293.15)
    with pytest.raises(IndexError):
        sup.update(op(), channel=4)


def test_external_request_is_recorded_and_resets_reference():
    sup = started(n_channels=2)
    sup.update(op(p=8.3), channel=0)                       # small change, kept
    ds = sup.request_reinit()
    assert [d.channel for d in ds] == [0, 1]
    assert all(d.reinit and d.reason == "bench_request" for d in ds)
    assert sup.reference(0).p_gas_bar == pytest.approx(8.3)
    (d,) = sup.request_reinit(channel=1, reason="diagnostic")
    assert d.reason == "diagnostic" and sup.reinit_log[-1] is d


def test_log_records_every_decision_and_is_bounded():
    sup = FuzzySupervisor(SupervisorConfig(log_length=50, reinit_log_length=5))
    sup.update(op(), t_s=0.0)
    sup.update(op(u=10.0), t_s=0.04)
    sup.update(op(u=10.0), t_s=0.08)
    sup.update(op(u=10.0, p=9.3), t_s=0.12)
    sup.request_reinit(t_s=0.16)
    log = sup.log
    assert [d.reason for d in log] == ["startup", "supply_voltage", "none", "gas_pressure",
                                       "bench_request"]
    assert [d.seq for d in log] == sorted(d.seq for d in log)
    assert [d.t_s for d in log] == [0.0, 0.04, 0.08, 0.12, 0.16]
    json.dumps([d.as_dict() for d in log])
    for _ in range(200):
        sup.update(op(u=10.0, p=9.3))
    assert len(sup.log) == 50
    assert [d.reason for d in sup.reinit_log][-3:] == ["supply_voltage", "gas_pressure",
                                                       "bench_request"]
    for k in range(10):
        sup.update(op(u=13.5 if k % 2 else 10.0, p=9.3))
    assert len(sup.reinit_log) == 5


def test_accepts_the_plant_operating_point_duck_typed():
    @dataclass(frozen=True)
    class PlantOP:                       # like ecu_emulator.plant.OperatingPoint
        u_supply_V: float = 12.0
        p_gas_bar: float = 9.3
        coil_temp_C: float = 58.7

    sup = FuzzySupervisor()
    sup.update(PlantOP())
    assert sup.reference().coil_temp_K == pytest.approx(331.85)
    assert sup.update(PlantOP(coil_temp_C=90.0)).reason == "coil_temperature"
    with pytest.raises(TypeError):
        sup.update(object())


def test_smoothing_delays_but_does_not_miss_a_step():
    sup = started(smoothing=0.3)
    ds = [sup.update(op(u=10.0)) for _ in range(10)]
    first = next(k for k, d in enumerate(ds) if d.reinit)
    assert first >= 1 and ds[first].reason == "supply_voltage"


def test_decision_is_immutable():
    d = FuzzySupervisor().update(op())
    assert isinstance(d, Decision)
    with pytest.raises(AttributeError):
        d.reinit = False


@pytest.mark.parametrize("speeds, dn", [((None, None), None), ((3000.0, None), None),
                                        ((None, 2500.0), None), ((3000.0, 2500.0), 500.0)])
def test_the_deltas_are_the_signed_changes_in_variable_order(speeds, dn):
    """``FuzzySupervisor._deltas`` (the per-cycle fast path): every
    variable's change since the reference, in ``Variable`` order; the engine
    speed only where both sides have one."""
    from ecu_emulator.controller.supervisor import SupervisorInput, Variable
    x = SupervisorInput(13.25, 7.75, 330.0, speeds[0])
    ref = SupervisorInput(12.0, 8.25, 301.5, speeds[1])
    got = FuzzySupervisor._deltas(x, ref)
    assert list(got) == list(Variable)
    assert got == {Variable.SUPPLY_VOLTAGE: 1.25, Variable.GAS_PRESSURE: -0.5,
                   Variable.COIL_TEMPERATURE: 28.5, Variable.ENGINE_SPEED: dn}
