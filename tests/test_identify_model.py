"""Parameter coordinates of the fit stay finite however wide a confidence bound is."""

import math

from bench_tool.identify.model import ParamSpec


def test_log_parameter_saturates_instead_of_overflowing():
    spec = ParamSpec("mechanics.mass_kg", "kg", prior=4e-3, lo=1e-4, hi=1.0, log=True, source="test")
    assert spec.from_z(spec.to_z(5e-3)) == 5e-3 or math.isclose(spec.from_z(spec.to_z(5e-3)), 5e-3)
    assert math.isfinite(spec.from_z(1e6)) and spec.from_z(1e6) > 1e300
    assert spec.from_z(-1e6) >= 0.0


def test_a_magnetic_description_moves_between_spaces_and_back():
    """A space's magnetic description, put into a space with another one, makes that space
    the same model in its magnetics (boxes, values, free set, iron) and leaves its mechanics
    alone; putting the old one back restores it exactly."""
    from bench_tool.identify.model import KNEE, make_space

    paper = make_space()
    paper.values["mechanics.mass_kg"] *= 1.7
    knee = make_space()
    knee.use_single_iron(knee=True)
    knee.values["coil.n_turns"] = 333.0
    knee.values["magnetic.a_core_m2"] *= 2.0
    assert (paper.magnetic_variant, knee.magnetic_variant) == ("paper", "single-knee")
    before = paper.copy()
    moved = paper.copy()
    moved.set_magnetics(knee.magnetics())
    assert moved.magnetic_variant == "single-knee" and moved.iron == "single"
    assert moved.build_params(moved.values) == knee.build_params(
        knee.values | {"mechanics.mass_kg": paper.values["mechanics.mass_kg"]})
    assert KNEE in moved.free and "magnetic.a_core_m2" in moved.free
    assert moved.specs["magnetic.a_core_m2"] == knee.specs["magnetic.a_core_m2"]
    assert moved.values["mechanics.mass_kg"] == paper.values["mechanics.mass_kg"]
    moved.set_magnetics(before.magnetics())
    assert KNEE not in moved.specs and KNEE not in moved.values
    assert (moved.specs, moved.values, set(moved.free), moved.iron) == (
        before.specs, before.values, set(before.free), before.iron)
