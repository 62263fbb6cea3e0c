"""ADC model: resolution, noise, calibration residuals, seeding, sampling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ecu_emulator.controller.acquisition import (Acquisition, AcquisitionConfig, AdcChannel,
                                                 AdcChannelSpec)
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_event


@pytest.fixture(scope="module")
def trace():
    return simulate_event(default_injector(), OperatingPoint(), DrivePattern())


def test_ideal_channel_quantises_to_the_lsb_and_clips_at_full_scale():
    spec = AdcChannelSpec("x", "V", -1.0, 1.0, bits=8)
    ch = AdcChannel(spec, np.random.default_rng(0), noisy=False)
    x = np.array([0.0, 0.3, -0.77, 5.0, -5.0])
    y = ch.convert(x)
    lsb = 2.0 / 256
    assert spec.lsb == pytest.approx(lsb)
    np.testing.assert_allclose(y[:3], np.round((x[:3] + 1) / lsb) * lsb - 1, atol=1e-12)
    assert np.all(np.abs(y[:3] - x[:3]) <= lsb / 2 + 1e-12)
    assert y[3] == pytest.approx(1.0 - lsb) and y[4] == pytest.approx(-1.0)
    assert ch.n_clipped == 2


def test_noise_rms_offset_and_gain_follow_the_spec():
    spec = AdcChannelSpec("i", "A", -5.0, 5.0, 16, noise_rms=2e-3, offset_rms=1e-3,
                          gain_error_rms=1e-2)
    ch = AdcChannel(spec, np.random.default_rng(3), noisy=True)
    y = ch.convert(np.full(20000, 1.0))
    assert np.std(y) == pytest.approx(2e-3, rel=0.05)
    assert np.mean(y) == pytest.approx(ch.gain * 1.0 + ch.offset, abs=1e-4)
    assert ch.offset != 0.0 and ch.gain != 1.0


def test_channels_are_seeded_reproducible_and_independent(trace):
    a1 = Acquisition(4, seed=7).sample_event(0, trace)
    a2 = Acquisition(4, seed=7).sample_event(0, trace)
    b = Acquisition(4, seed=8).sample_event(0, trace)
    np.testing.assert_array_equal(a1.i_coil_A, a2.i_coil_A)
    assert not np.array_equal(a1.i_coil_A, b.i_coil_A)
    acq = Acquisition(4, seed=7)
    e0, e1 = acq.sample_event(0, trace), acq.sample_event(1, trace)
    c0, c1 = acq.coil_current[0], acq.coil_current[1]
    n0 = e0.i_coil_A - (c0.gain * trace.i_coil_A + c0.offset)      # the random part only
    n1 = e1.i_coil_A - (c1.gain * trace.i_coil_A + c1.offset)
    assert abs(np.corrcoef(n0, n1)[0, 1]) < 0.2
    assert (c0.offset, c0.gain) != (c1.offset, c1.gain)


def test_sampled_event_carries_what_the_controller_may_see(trace):
    ev = Acquisition(1, seed=0).sample_event(0, trace)
    assert ev.t_s.shape == ev.u_coil_V.shape == ev.i_coil_A.shape == ev.u_supply_V.shape
    assert ev.dt_s == pytest.approx(1e-5)                    # 100 kHz
    assert ev.t_off_s == pytest.approx(4.5e-3)
    assert ev.edges_s[0] == 0.0 and 4.5e-3 in ev.edges_s
    assert ev.i_coil_zero_A.size == AcquisitionConfig().n_pretrigger
    assert not hasattr(ev, "lift_m") and not hasattr(ev, "flux_Wb")
    # noise present but small: the current is within 10 mA of the truth
    assert 0 < np.max(np.abs(ev.i_coil_A - trace.i_coil_A)) < 10e-3


def test_noise_off_leaves_only_quantisation(trace):
    ev = Acquisition(1, AcquisitionConfig(noise=False), seed=0).sample_event(0, trace)
    lsb = AcquisitionConfig().coil_current.lsb
    assert np.max(np.abs(ev.i_coil_A - trace.i_coil_A)) <= lsb / 2 + 1e-12
    assert np.all(ev.i_coil_zero_A == 0.0)


def test_wrong_sample_rate_is_refused(trace):
    acq = Acquisition(1, dataclasses.replace(AcquisitionConfig(), sample_rate_hz=50e3))
    with pytest.raises(ValueError, match="ADC runs at 50000 Hz"):
        acq.sample_event(0, trace)


def test_spec_validation():
    with pytest.raises(ValueError, match="hi must exceed lo"):
        AdcChannelSpec("x", "V", 1.0, 0.0)
    with pytest.raises(ValueError, match="noise_rms"):
        AdcChannelSpec("x", "V", 0.0, 1.0, noise_rms=-1.0)
