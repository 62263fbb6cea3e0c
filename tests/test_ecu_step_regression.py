"""``Ecu.step()`` gives the recorded results (tests/data/ecu_step_reference_*.npz).

The scenarios and the recorder are ``scripts/record_ecu_reference.py``; after
an intended change of the controller's behaviour regenerate the references
with ``.venv/bin/python scripts/record_ecu_reference.py`` (see its docstring).
Floats must agree within rtol 1e-9 (floating-point rounding of a faster
implementation), discrete fields (states, reasons, iterations, mode,
manual flags) and decision strings exactly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scripts_module import load_script

ref = load_script("record_ecu_reference")

RTOL = 1e-9
ATOL = 1e-15          # energies of a needle at rest are ~1e-12 and below


def _first_difference(name: str, fields: tuple[str, ...], got: np.ndarray,
                      want: np.ndarray, close) -> str | None:
    bad = ~close(got, want)
    if not bad.any():
        return None
    k = tuple(int(v) for v in np.argwhere(bad)[0])
    return (f"{name}: first difference at cycle {k[0]}, "
            f"{'cylinder slot ' + str(k[1]) + ', ' if len(k) == 3 else ''}field "
            f"{fields[k[-1]]}: got {got[k]!r}, recorded {want[k]!r}")


@pytest.mark.parametrize("scenario", ref.SCENARIOS, ids=lambda s: s.name)
def test_step_matches_the_recorded_reference(scenario):
    path = ref.reference_path(scenario.name)
    assert path.exists(), f"{path} missing: run scripts/record_ecu_reference.py"
    with np.load(path) as z:
        want = {k: z[k] for k in z.files}
    got = ref.run_scenario(scenario)
    assert got["cyl_float"].shape == want["cyl_float"].shape

    def close(a, b):
        return np.isclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True)

    def equal(a, b):
        return a == b

    problems = [
        _first_difference("cylinder", ref.CYL_FLOAT_FIELDS, got["cyl_float"], want["cyl_float"],
                          close),
        _first_difference("cylinder", ref.CYL_INT_FIELDS, got["cyl_int"], want["cyl_int"], equal),
        _first_difference("status", ref.STATUS_FLOAT_FIELDS, got["status_float"],
                          want["status_float"], close),
        _first_difference("status", ref.STATUS_INT_FIELDS, got["status_int"],
                          want["status_int"], equal),
        _first_difference("manual", tuple(f"cyl{i + 1}" for i in range(got["manual"].shape[1])),
                          got["manual"], want["manual"], equal),
    ]
    problems = [p for p in problems if p]
    assert not problems, "\n".join(problems)
    got_dec, want_dec = json.loads(str(got["decisions"])), json.loads(str(want["decisions"]))
    for k, (g, w) in enumerate(zip(got_dec, want_dec)):
        assert g == w, f"decisions differ at cycle {k}: got {g}, recorded {w}"


def test_a_changed_result_is_detected():
    """The comparison can fail: a perturbed energy in the first scenario's
    arrays is reported (guards against a test that compares nothing)."""
    sc = ref.SCENARIOS[0]
    with np.load(ref.reference_path(sc.name)) as z:
        want = z["cyl_float"].copy()
    got = want.copy()
    j = ref.CYL_FLOAT_FIELDS.index("w_open")
    got[5, 1, j] *= 1.0 + 1e-7
    msg = _first_difference("cylinder", ref.CYL_FLOAT_FIELDS, got, want,
                            lambda a, b: np.isclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True))
    assert msg is not None and "cycle 5" in msg and "w_open" in msg
