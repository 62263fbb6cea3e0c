"""The fast integrator against the solve_ivp reference (issue: impact times
within 1 us, bouncing energy within 1 %, current within 0.5 % of its peak RMS)."""

import numpy as np
import pytest

from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, make_effect, simulate_event
from ecu_emulator.plant.reference import simulate_event_reference

BASE = DrivePattern()
V_SIGNIFICANT = 0.02  # m/s; a rebound at this speed rises < 10 nm
CASES = {
    "fig5_no_brakes": (OperatingPoint(), BASE, ()),
    "fig5_both_brakes": (OperatingPoint(), BASE.with_brakes(1.47e-3, 0.36e-3, 0.97e-3, 0.616e-3), ()),
    "cold_high_voltage": (OperatingPoint(16.0, 0.0, -40.0), BASE, ()),
    "hot_low_voltage": (OperatingPoint(10.0, 10.0, 120.0), BASE, ()),
    "eddy_and_leakage": (OperatingPoint(13.5, 8.0, 20.0), BASE.with_brakes(1.3e-3, 0.2e-3, 0.5e-3, 0.3e-3),
                         (make_effect("eddy_current", 800.0), make_effect("flux_leakage", 0.4))),
    "no_sense_stage_brakes": (OperatingPoint(), BASE.with_brakes(1.4e-3, 0.3e-3, 0.9e-3, 0.5e-3), ()),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fast_integrator_matches_reference(case):
    op, pattern, effects = CASES[case]
    params = default_injector()
    if case == "no_sense_stage_brakes":
        params = params.with_changes(**{"power_stage.sense_stage": False})
    fast = simulate_event(params, op, pattern, effects)
    ref = simulate_event_reference(params, op, pattern, effects)

    # The same impacts, one by one, within 1 us. Micro-impacts whose rebound
    # ends below the rest threshold (v_stick) may end the bounce sequence one
    # impact earlier or later; they rise less than 10 nm and are not compared.
    def significant(trace):
        return [im for im in trace.impacts if abs(im.v_before_m_s) > V_SIGNIFICANT]
    fast_imp, ref_imp = significant(fast), significant(ref)
    assert len(ref_imp) > 0
    assert len(fast_imp) == len(ref_imp)
    for a, b in zip(fast_imp, ref_imp):
        assert a.stop == b.stop
        assert abs(a.t_s - b.t_s) < 1e-6
    for stop in ("pole", "seat"):
        w_ref = ref.bouncing_energy(stop)
        assert fast.bouncing_energy(stop) == pytest.approx(w_ref, rel=0.01, abs=1e-9)
    rms = np.sqrt(np.mean((fast.i_coil_A - ref.i_coil_A) ** 2))
    assert rms < 0.005 * np.max(np.abs(ref.i_coil_A))
    assert np.max(np.abs(fast.lift_m - ref.lift_m)) < 0.01 * params.mechanics.stroke_m
