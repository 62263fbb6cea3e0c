"""Out-of-range parameters, tables and patterns are refused with a message
that names the parameter and the allowed range."""

import pytest

from ecu_emulator.plant import (BHCurve, BrakePulse, DrivePattern, OperatingPoint, default_injector,
                                make_effect, saturating_curve)
from ecu_emulator.plant.drive import DriveState

BAD_VALUES = [
    ("mechanics.mass_kg", -1e-3, "mass_kg"),
    ("mechanics.mass_kg", 0.0, "mass_kg"),
    ("mechanics.k_res_upper", 1.0, "k_res_upper"),
    ("mechanics.k_res_lower", 0.0, "k_res_lower"),
    ("mechanics.k_res_lower", 1.5, "k_res_lower"),
    ("mechanics.stroke_m", -1e-4, "stroke_m"),
    ("mechanics.k_damping_Ns_per_m", -0.1, "k_damping_Ns_per_m"),
    ("coil.r20_ohm", 0.0, "r20_ohm"),
    ("coil.n_turns", 0.0, "n_turns"),
    ("magnetic.a_gap_m2", -1e-6, "a_gap_m2"),
    ("magnetic.g_residual_m", 0.0, "g_residual_m"),
    ("power_stage.u_clamp_V", 0.0, "u_clamp_V"),
]


@pytest.mark.parametrize("name, value, needle", BAD_VALUES)
def test_out_of_range_parameter_is_named(name, value, needle):
    with pytest.raises(ValueError, match=needle) as err:
        default_injector().with_changes(**{name: value})
    assert "allowed range" in str(err.value)


def test_nan_parameter_is_refused():
    with pytest.raises(ValueError, match="mass_kg"):
        default_injector().with_changes(**{"mechanics.mass_kg": float("nan")})


def test_unknown_parameter_is_refused():
    with pytest.raises(ValueError, match="unknown parameter"):
        default_injector().with_changes(**{"mechanics.colour": 1.0})


@pytest.mark.parametrize("h, b, needle", [
    ((0.0, 100.0, 50.0, 200.0), (0.0, 0.5, 0.6, 1.0), "strictly increasing"),
    ((0.0, 100.0, 200.0, 300.0), (0.0, 0.5, 0.4, 1.0), "strictly increasing"),
    ((10.0, 100.0, 200.0), (0.0, 0.5, 1.0), "start at H=0"),
    ((0.0, 100.0), (0.0, 0.5), ">= 3"),
    ((0.0, 1e5, 2e5), (0.0, 1.0, 1.0001), "mu_0"),
    ((0.0, 100.0, float("inf")), (0.0, 0.5, 1.0), "finite"),
])
def test_bad_bh_table_is_refused(h, b, needle):
    with pytest.raises(ValueError, match=needle):
        BHCurve("test", h, b)


def test_bh_inverse_table_inverts_the_curve():
    curve = saturating_curve("x", 1500.0, 1.5, source="test")
    for h, b in zip(curve.h_A_per_m[1::7], curve.b_T[1::7]):
        assert curve.h_of_b(b) == pytest.approx(h, rel=2e-2, abs=2.0)
    assert curve.h_of_b(-0.7) == pytest.approx(-curve.h_of_b(0.7))


@pytest.mark.parametrize("kwargs, needle", [
    (dict(u_supply_V=-1.0), "u_supply_V"),
    (dict(p_gas_bar=-0.5), "p_gas_bar"),
    (dict(coil_temp_C=500.0), "coil_temp_C"),
])
def test_bad_operating_point(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        OperatingPoint(**kwargs)


def test_bad_drive_patterns():
    with pytest.raises(ValueError, match="t_p_s"):
        BrakePulse(-1e-4, 1e-4)
    with pytest.raises(ValueError, match="t_b_s"):
        BrakePulse(1e-4, -1e-4)
    with pytest.raises(ValueError, match="end before the main pulse ends"):
        DrivePattern(t_inj_s=2e-3, brake_open=BrakePulse(1.9e-3, 0.2e-3))
    with pytest.raises(ValueError, match="inside the record"):
        DrivePattern(brake_close=BrakePulse(3.0e-3, 1.0e-3))
    with pytest.raises(ValueError, match="t_inj_s"):
        DrivePattern(t_inj_s=0.0)


def test_drive_edges_follow_the_paper():
    """Opening brake switches the supply off, closing brake switches it on (section 4.2)."""
    pat = DrivePattern(t_inj_s=4e-3).with_brakes(1.2e-3, 0.2e-3, 0.5e-3, 0.3e-3)
    t, s = pat.edges(sense_stage=True)
    assert list(t) == pytest.approx([0.0, 1.2e-3, 1.4e-3, 4e-3, 4.5e-3, 4.8e-3])
    assert list(s) == [DriveState.SUPPLY, DriveState.SENSE, DriveState.SUPPLY, DriveState.SENSE,
                       DriveState.SUPPLY, DriveState.SENSE]
    t, s = pat.edges(sense_stage=False)
    assert s[1] == DriveState.OFF


@pytest.mark.parametrize("name, strength, needle", [
    ("eddy_current", -1.0, "strength"),
    ("impact_law", 1.0, r"\[0, 1\)"),
    ("no_such_effect", 1.0, "unknown effect"),
])
def test_bad_effects(name, strength, needle):
    with pytest.raises(ValueError, match=needle):
        make_effect(name, strength)
