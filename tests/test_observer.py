"""Observers against the true plant: magnetic model, position, energy, Eq. 14."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ecu_emulator.controller.acquisition import Acquisition, AcquisitionConfig
from ecu_emulator.controller.observer import (AutoZero, MagneticModel, ObserverConfig,
                                              PositionObserver, TemperatureObserver,
                                              find_steady_state, lift_error_stats, motion_onset)
from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_batch

NO_BRAKE = DrivePattern()
BRAKED = DrivePattern().with_brakes(1.45e-3, 0.27e-3, 0.97e-3, 0.60e-3)


@pytest.fixture(scope="module")
def traces():
    p = default_injector()
    return dict(zip(("no_brake", "braked"), simulate_batch(p, [OperatingPoint()] * 2,
                                                           [NO_BRAKE, BRAKED])))


def observe(trace, noise=True, seed=1, bias_C=0.0, drift_model="two-term"):
    """Sample one event (after 32 auto-zero events) and reconstruct it."""
    acq = Acquisition(1, AcquisitionConfig(noise=noise), seed=seed)
    az = AutoZero()
    for _ in range(32):
        ev = az.apply(acq.sample_event(0, trace))
    temp = TemperatureObserver(default_injector().coil, initial_C=20.0, bias_C=bias_C)
    temp.update(ev)
    obs = PositionObserver(config=ObserverConfig(drift_model=drift_model))
    return obs.reconstruct(ev, temp.resistance_ohm), temp


# ------------------------------------------------------------- magnetic model

def test_magnetic_model_inverts_eq7_both_ways():
    m = MagneticModel()
    i = np.array([0.05, 0.3, 1.0, 2.26, 3.5])
    for x in (0.0, 120e-6, 300e-6):
        phi = m.flux_Wb(i, x)                         # scalar lift: table inversion
        np.testing.assert_allclose(m.current_A(phi, x), i, rtol=1e-6)
        np.testing.assert_allclose(m.flux_Wb(i, np.full(i.shape, x)), phi, rtol=1e-6)
        np.testing.assert_allclose(m.lift_m(phi, i), x, atol=1e-9)
    assert m.flux_Wb(-1.0, 0.0) == pytest.approx(-m.flux_Wb(1.0, 0.0))


def test_magnetic_model_matches_the_plant_flux(traces):
    tr = traces["no_brake"]
    m = MagneticModel()
    ok = tr.i_coil_A > 0.05
    np.testing.assert_allclose(m.lift_m(tr.flux_Wb[ok], tr.i_coil_A[ok]), tr.lift_m[ok],
                               atol=0.2e-6)


# ------------------------------------------------------------- position

@pytest.mark.parametrize("name", ["no_brake", "braked"])
def test_lift_matches_true_lift_without_noise(traces, name):
    tr = traces[name]
    rec, _ = observe(tr, noise=False)
    st = lift_error_stats(tr.t_s, tr.lift_m, rec, tuple(im.t_s for im in tr.impacts[:6]))
    assert st["rms_m"] < 0.5e-6
    assert max(abs(e) for e in st["at_impacts_m"]) < 1.5e-6


@pytest.mark.parametrize("name", ["no_brake", "braked"])
def test_lift_with_noise_and_with_a_20K_temperature_error(traces, name):
    tr = traces[name]
    for bias in (0.0, 20.0):
        rec, _ = observe(tr, noise=True, bias_C=bias)
        st = lift_error_stats(tr.t_s, tr.lift_m, rec)
        assert st["rms_m"] < 2.0e-6, (bias, st)


def test_resistance_error_needs_the_charge_term(traces):
    """A 20 K error in the temperature estimate is a 7 % resistance error;
    a plain linear drift correction leaves tens of um of error, the
    two-term correction removes it."""
    tr = traces["no_brake"]
    bad, _ = observe(tr, noise=False, bias_C=20.0, drift_model="time")
    good, _ = observe(tr, noise=False, bias_C=20.0, drift_model="two-term")
    e_bad = lift_error_stats(tr.t_s, tr.lift_m, bad)["rms_m"]
    e_good = lift_error_stats(tr.t_s, tr.lift_m, good)["rms_m"]
    assert e_bad > 5e-6 and e_good < 1e-6


@pytest.mark.parametrize("name", ["no_brake", "braked"])
def test_eq16_energy_agrees_with_eq15(traces, name):
    """Without noise the Eq. 16 energy is the Eq. 15 one within 10 % (measured: within
    1 % without brake, 1-7 % with). With the ADC's noise it scatters by its own
    standard deviation sigma (measured over 12 noise seeds: 2.6 % of W without brake,
    ~5e-6 J with brake, where W is about as small) and is biased up by about one
    sigma (noise adds energy): each seed within [-4 sigma, +5 sigma] of that band."""
    tr = traces[name]
    for stop in ("pole", "seat"):
        w15 = tr.bouncing_energy(stop)
        clean = observe(tr, noise=False)[0].bouncing_energy(stop)
        assert clean == pytest.approx(w15, rel=0.1), (stop, w15, clean)
        noisy = np.array([observe(tr, noise=True, seed=s)[0].bouncing_energy(stop)
                          for s in range(1, 13)])
        sigma = float(np.std(noisy))
        assert sigma < 0.05 * traces["no_brake"].bouncing_energy(stop)
        lo, hi = 0.9 * w15 - 4 * sigma, 1.1 * w15 + 5 * sigma
        assert np.all((noisy > lo) & (noisy < hi)), (stop, w15, sigma, noisy)


def test_observer_needs_no_lift_or_flux(traces):
    """The reconstruction uses only what the ECU measures (coil voltage and current,
    supply): the plant trace's hidden fields (lift, flux, velocity, impacts) poisoned
    with NaN give the same reconstruction, bit for bit, as the true trace, and that
    reconstruction does follow the true lift."""
    tr = traces["braked"]
    nan = np.full(tr.t_s.shape, np.nan)
    blind = dataclasses.replace(tr, lift_m=nan, flux_Wb=nan, velocity_m_s=nan,
                                impact_table=tr.impact_table[:0], n_impacts_total=0)
    rec_true = PositionObserver().reconstruct(
        Acquisition(1, AcquisitionConfig(noise=False), seed=0).sample_event(0, tr), 5.3)
    rec_blind = PositionObserver().reconstruct(
        Acquisition(1, AcquisitionConfig(noise=False), seed=0).sample_event(0, blind), 5.3)
    np.testing.assert_array_equal(rec_blind.lift_m, rec_true.lift_m)
    np.testing.assert_array_equal(rec_blind.flux_Wb, rec_true.flux_Wb)
    assert lift_error_stats(tr.t_s, tr.lift_m, rec_blind)["rms_m"] < 2e-6


# ------------------------------------------------------------- temperature

def test_eq14_temperature_and_resistance_of_a_scattered_coil():
    p0 = default_injector()
    hot = p0.with_changes(**{"coil.r20_ohm": 4.6 * 1.1})      # +10 % resistance
    trs = simulate_batch([p0, hot], [OperatingPoint(coil_temp_C=80.0)] * 2, NO_BRAKE)
    for params, tr in zip((p0, hot), trs):
        ev = Acquisition(1, AcquisitionConfig(noise=False), seed=0).sample_event(0, tr)
        t = TemperatureObserver(p0.coil)
        assert t.update(ev) is not None
        # the nominal law at the estimate gives the coil's true resistance
        assert t.resistance_ohm == pytest.approx(params.coil.resistance_ohm(80.0), rel=2e-3)
    assert t.estimate_C > 100.0          # read as a hotter nominal coil


def test_no_steady_state_while_a_brake_is_in_the_window():
    late = DrivePattern().with_brakes(4.0e-3, 0.1e-3, None, None)
    tr = simulate_batch(default_injector(), [OperatingPoint()], late)[0]
    ev = Acquisition(1, AcquisitionConfig(noise=False)).sample_event(0, tr)
    assert find_steady_state(ev, 0.5e-3, 50e-6, 5e-3) is None
    t = TemperatureObserver(initial_C=33.0)
    assert t.update(ev) is None and t.estimate_C == 33.0


# ------------------------------------------------------------- onsets, auto-zero

def test_motion_onset_ignores_a_noise_spike_near_the_seat(traces):
    tr = traces["no_brake"]
    clean = motion_onset(tr.t_s, tr.lift_m, tr.stroke_m, tr.t_off_s)
    x = tr.lift_m.copy()
    x[5:8] = 30e-6
    spiky = motion_onset(tr.t_s, x, tr.stroke_m, tr.t_off_s)
    assert spiky == clean
    assert 1.0e-3 < clean.lift_off_s < 1.4e-3 and 0.6e-3 < clean.release_s < 1.0e-3


def test_auto_zero_removes_channel_offsets(traces):
    acq = Acquisition(1, seed=4)
    az = AutoZero()
    for _ in range(32):
        ev = az.apply(acq.sample_event(0, traces["no_brake"]))
    assert az.offset_i_A == pytest.approx(acq.coil_current[0].offset, abs=1e-4)
    assert az.offset_u_V == pytest.approx(acq.coil_voltage[0].offset, abs=1e-3)
    assert ev.i_coil_zero_A.size == 0


def test_the_two_term_solve_is_numpys_solve_and_refuses_a_singular_system():
    """The drift correction's 2x2 solve (LAPACK directly) gives
    ``np.linalg.solve``'s numbers bit for bit, and a singular system raises
    LinAlgError, which ``CylinderController.measure`` counts as a missing
    measurement."""
    from ecu_emulator.controller.observer import _solve_2x2
    rng = np.random.default_rng(7)
    for _ in range(200):
        a = rng.normal(size=4) * 10.0 ** rng.uniform(-8, 2, size=4)
        e = rng.normal(size=2) * 1e-6
        assert _solve_2x2(a, e[0], e[1]) == tuple(np.linalg.solve(a.reshape(2, 2), e))
    with pytest.raises(np.linalg.LinAlgError):
        _solve_2x2(np.array([1.0, 2.0, 2.0, 4.0]), 1.0, 1.0)


# ------------------------------------------------------------- at the optimum, on the scatter

def test_eq16_within_1_3x_of_eq15_at_the_settled_optimum_on_scatter_injectors():
    """Issue 13: at each injector's settled optimum (its W_best pattern, the
    ECU's ADC noise and rail ripple, auto-zero settled), the energy the
    controller computes (Eq. 16) over the true one (Eq. 15), mean over 30
    cycles: the median over five injectors from the scatter (study seed 2,
    neither the seed the observer was developed on nor the held-out one)
    within 1.3x either way at both stops (measured: opening 0.88-1.04,
    median 1.02; closing 0.76-1.53, median 1.16). The observer before issue
    13 fails here: closing 1.96-2.92, median 2.44 (the ADC noise squared
    into the seat energy); its opening (1.02) fails on other injectors
    (seed 0: 2.8x on one in four, an unbridged switch-off edge)."""
    from ecu_emulator.studies.metrics import QUICK_SEARCH
    from ecu_emulator.studies.observer_accuracy import (ObserverCheck, check_injector,
                                                        summarize_checks)
    check = ObserverCheck(seed=2, settle=40, cycles=30, space=QUICK_SEARCH)
    res = [check_injector(i, check) for i in range(5)]
    summary = summarize_checks(res)
    ratios = {s: [round(r["stops"][s]["ratio"], 2) for r in res] for s in ("opening", "closing")}
    for stop in ("opening", "closing"):
        assert 1 / 1.3 <= summary[stop]["median_ratio"] <= 1.3, (stop, ratios)


def test_auto_zero_measures_the_channels_white_noise(traces):
    """The auto-zero's noise variances are the converters' specified white
    noise (0.5 mA, 10 mV RMS) within 20 % after 32 events (quantisation adds
    a little), and 0 for an ideal converter."""
    acq = Acquisition(1, AcquisitionConfig(noise=True), seed=3)
    az = AutoZero()
    for _ in range(32):
        az.apply(acq.sample_event(0, traces["no_brake"]))
    var_u, var_i = az.noise_var
    assert math.sqrt(var_u) == pytest.approx(10e-3, rel=0.2)
    assert math.sqrt(var_i) == pytest.approx(0.5e-3, rel=0.2)
    ideal = AutoZero()
    ideal.apply(Acquisition(1, AcquisitionConfig(noise=False), seed=3).sample_event(0, traces["no_brake"]))
    assert ideal.noise_var == (0.0, 0.0)
