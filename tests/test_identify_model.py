"""Parameter coordinates of the fit stay finite however wide a confidence bound is."""

import math

from bench_tool.identify.model import ParamSpec


def test_log_parameter_saturates_instead_of_overflowing():
    spec = ParamSpec("mechanics.mass_kg", "kg", prior=4e-3, lo=1e-4, hi=1.0, log=True, source="test")
    assert spec.from_z(spec.to_z(5e-3)) == 5e-3 or math.isclose(spec.from_z(spec.to_z(5e-3)), 5e-3)
    assert math.isfinite(spec.from_z(1e6)) and spec.from_z(1e6) > 1e300
    assert spec.from_z(-1e6) >= 0.0
