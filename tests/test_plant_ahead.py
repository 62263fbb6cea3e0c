"""The plant simulated ahead on its background thread (plant/ahead.py)
gives the traces of the inline batch, in order, and its errors."""

from __future__ import annotations

import os
import select
import signal
import threading

import numpy as np
import pytest

from ecu_emulator.plant import BrakePulse, DrivePattern, OperatingPoint, default_injector
from ecu_emulator.plant import ahead
from ecu_emulator.plant.simulate import simulate_batch

SIGNALS = ("t_s", "u_coil_V", "i_coil_A", "flux_Wb", "lift_m", "velocity_m_s", "drive",
           "impact_table")


def _events():
    """Four different events: operating points and brakes differ per event."""
    p = default_injector()
    ops = [OperatingPoint(u_supply_V=u, p_gas_bar=g, coil_temp_C=t)
           for u, g, t in ((12.0, 7.0, 20.0), (10.0, 9.0, 60.0), (14.0, 5.0, 90.0),
                           (13.0, 8.0, 30.0))]
    pats = [DrivePattern(),
            DrivePattern(brake_open=BrakePulse(1.3e-3, 0.15e-3)),
            DrivePattern(brake_close=BrakePulse(0.4e-3, 0.2e-3)),
            DrivePattern(brake_open=BrakePulse(1.2e-3, 0.1e-3),
                         brake_close=BrakePulse(0.5e-3, 0.15e-3))]
    return [p] * 4, ops, pats


def test_traces_ahead_are_the_inline_batch_in_order():
    params, ops, pats = _events()
    inline = simulate_batch(params, ops, pats)
    got = list(ahead.traces(params, ops, pats, background=True))
    assert len(got) == 4
    for k, (a, b) in enumerate(zip(got, inline)):
        assert a.operating_point == ops[k] and a.pattern == pats[k]
        for name in SIGNALS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name),
                                          err_msg=f"event {k}: {name}")
        assert a.n_impacts_total == b.n_impacts_total
    # the events differ, so an order mix-up would have been seen above
    assert not np.array_equal(inline[0].lift_m, inline[1].lift_m)


def test_inline_mode_is_the_batch():
    params, ops, pats = _events()
    got = list(ahead.traces(params, ops, pats, background=False))
    want = simulate_batch(params, ops, pats)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a.lift_m, b.lift_m)


def test_the_events_run_on_the_plant_thread():
    """Each event is integrated on the plant's thread, not the caller's
    (the caller's Python runs meanwhile: the kernel is compiled nogil)."""
    params, ops, pats = _events()
    seen = []
    orig = ahead.simulate_event

    def spy(*args, **kwargs):
        seen.append(threading.get_ident())
        return orig(*args, **kwargs)

    ahead.simulate_event = spy
    try:
        it = ahead.traces(params[:1] * 3, ops[:3], pats[:3])
        first = next(it)
        rest = list(it)
    finally:
        ahead.simulate_event = orig
    assert len(seen) == 3 and threading.get_ident() not in seen
    assert first.lift_m.size > 0 and len(rest) == 2


def test_a_failing_event_raises_in_order_after_the_good_ones():
    params, ops, pats = _events()
    params = [params[0], None, params[0]]          # the second cannot be packed
    it = ahead.traces(params, ops[:3], pats[:3])
    assert next(it).lift_m.size > 0
    with pytest.raises(AttributeError):
        next(it)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork is POSIX-only")
def test_a_forked_child_gets_its_own_plant_thread():
    """A child forked after the thread started has no copy of it: without
    a new one its first step would wait for ever."""
    params, ops, pats = _events()
    list(ahead.traces(params[:1], ops[:1], pats[:1]))      # the parent's thread exists
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                            # child
        try:
            tr = next(ahead.traces(params[:1], ops[:1], pats[:1]))
            os.write(w, b"ok" if tr.lift_m.size else b"empty")
        finally:
            os._exit(0)
    os.close(w)
    try:
        ready, _, _ = select.select([r], [], [], 60.0)
        answer = os.read(r, 16) if ready else b"no answer in 60 s"
    finally:
        if not ready:
            os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(r)
    assert answer == b"ok"
