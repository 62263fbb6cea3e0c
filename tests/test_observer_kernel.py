"""The compiled helpers give numpy's numbers bit for bit (plant/_numpy_exact.py).

The kernels of the observer, the energy, the table and the converters
replace numpy calls; ``Ecu.step``'s closed loop amplifies a difference in
the last bit to ~1e-9 within 50 cycles (found while compiling the
observer), so the reductions must round exactly as numpy does.
"""

from __future__ import annotations

import numpy as np
import pytest

from ecu_emulator.controller.acquisition import AdcChannel, AdcChannelSpec
from ecu_emulator.controller.dfp import _median as dfp_median
from ecu_emulator.plant._numpy_exact import interp, median, np_mean, np_sum
from ecu_emulator.plant.energy import EnergyWindow, bouncing_energy, window_integral

LENGTHS = [1, 2, 7, 8, 9, 15, 16, 17, 127, 128, 129, 255, 256, 257, 801, 1101, 4097]


@pytest.mark.parametrize("n", LENGTHS)
def test_sums_and_means_round_like_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, size=n)
    assert np_sum(a, 0, n) == np.sum(a)
    assert np_mean(a, 0, n) == np.mean(a)
    lo = n // 3
    assert np_sum(a, lo, n - lo) == np.sum(a[lo:])
    assert median(a, 0, n) == np.median(a)


def test_a_plain_loop_sum_would_differ():
    """The pairwise order matters: a left-to-right sum of the same values
    differs in the last bits (so the equality above is not trivial)."""
    rng = np.random.default_rng(0)
    diffs = 0
    for _ in range(50):
        a = rng.normal(size=801) * 10.0 ** rng.uniform(-6, 6, size=801)
        s = 0.0
        for v in a:
            s += v
        diffs += s != np_sum(a, 0, a.size)
    assert diffs > 0


@pytest.mark.parametrize("n", [1, 2, 5, 100, 8192])
def test_interp_matches_numpy(n):
    rng = np.random.default_rng(n)
    xp = np.cumsum(rng.uniform(0.1, 1.0, size=n))
    fp = rng.normal(size=n)
    for x in [*rng.uniform(xp[0] - 1, xp[-1] + 1, size=200), xp[0], xp[-1], xp[n // 2],
              -1e9, 1e9, np.nan]:
        got, want = interp(x, xp, fp), np.interp(x, xp, fp)
        assert got == want or (np.isnan(got) and np.isnan(want))


def test_dfp_median_matches_numpy():
    rng = np.random.default_rng(1)
    for n in range(1, 70):
        a = list(rng.normal(size=n))
        assert dfp_median(a) == float(np.median(a))
    assert np.isnan(dfp_median([1.0, float("nan"), 2.0]))


def _numpy_energy(t, lift, stroke, t_off, stop, w):
    """The numpy implementation the energy kernel replaced (Eqs. 15-16)."""
    lift = np.clip(lift, 0.0, stroke)
    if stop == "pole":
        t0, deadline, d = 0.0, w.t_deadline_open_s, stroke - lift
    else:
        t0, deadline, d = t_off, t_off + w.t_deadline_close_s, lift
    sel = t >= t0
    ts, ds = t[sel], d[sel]
    below = np.nonzero(ds <= w.arrival_tolerance * stroke)[0]
    start = deadline
    if below.size:
        j = below[0]
        level = w.arrival_tolerance * stroke
        t_arr = ts[0] if j == 0 else ts[j - 1] + (ts[j] - ts[j - 1]) * (ds[j - 1] - level) / (
            ds[j - 1] - ds[j])
        start = min(t_arr, deadline)
    end = start + w.t_window_s
    if stop == "pole":
        end = min(end, t_off)
    end = min(end, float(t[-1]))
    y = (d / stroke) ** 2
    if end <= start:
        return 0.0
    inner = (t > start) & (t < end)
    tt = np.concatenate([[start], t[inner], [end]])
    yy = np.concatenate([[np.interp(start, t, y)], y[inner], [np.interp(end, t, y)]])
    return float(np.trapezoid(yy, tt)) / w.t_window_s


def test_energy_kernel_matches_the_numpy_formula():
    rng = np.random.default_rng(2)
    t = np.arange(801) * 1e-5
    stroke, t_off = 3e-4, 4.5e-3
    base = stroke * np.clip(np.sin(np.pi * t / 7e-3) * 1.6, 0.0, 1.0)
    for _ in range(40):
        lift = base + rng.normal(0.0, 10.0 ** rng.uniform(-7, -4), size=t.size)
        w = EnergyWindow(t_window_s=rng.uniform(0.3e-3, 2e-3))
        for stop in ("pole", "seat"):
            assert bouncing_energy(t, lift, stroke, t_off, stop, w) == \
                _numpy_energy(t, lift, stroke, t_off, stop, w)
    y = rng.normal(size=t.size)
    assert window_integral(t, y, 1.234e-3, 5.678e-3) == pytest.approx(
        np.trapezoid(y[(t >= 1.24e-3) & (t <= 5.67e-3)], t[(t >= 1.24e-3) & (t <= 5.67e-3)]),
        abs=1e-4)


def test_energy_rejects_mismatched_records():
    with pytest.raises(ValueError, match="one length"):
        bouncing_energy(np.arange(5.0), np.zeros(4), 3e-4, 2.0, "pole")


def test_converter_record_draws_the_same_stream_as_two_conversions():
    spec = AdcChannelSpec("x", "V", -5.0, 5.0, 16, noise_rms=1e-3, offset_rms=1e-3,
                          gain_error_rms=1e-3)
    a = AdcChannel(spec, np.random.default_rng(3))
    b = AdcChannel(spec, np.random.default_rng(3))
    x = np.linspace(-6.0, 6.0, 300)
    rec, zero = a.convert_record(x, 50)
    np.testing.assert_array_equal(rec, b.convert(x))
    np.testing.assert_array_equal(zero, b.convert(np.zeros(50)))
    assert a.n_clipped == b.n_clipped > 0
    assert a.mean_reading(1.5, 16) == float(np.mean(b.convert(np.full(16, 1.5))))
