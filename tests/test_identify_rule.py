"""The rule for adding an effect (issue 10, ``candidates.verdict``): significant on held-out
data is not enough; at its best fit the effect must remove a substantial share of the held-out
misfit above the noise, or the misfit is something else and the result stays unexplained.

Constructed residuals (in noise units: white noise alone has an SSE of one per sample).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from bench_tool.identify.candidates import (MIN_MISFIT_SHARE, CandidateOptions, CandidateResult,
                                            MisfitShare, accept, compare, excess, misfit_share,
                                            rejudge, verdict)
from bench_tool.identify.fit import Residual
from bench_tool.identify.pipeline import best_partial, unexplained_reason

N = 4000           #: samples per channel and event


def _residual(current: list[np.ndarray], lift: list[np.ndarray] | None = None) -> Residual:
    return Residual(current, lift if lift is not None else [np.zeros(0)] * len(current), [])


def _model_error(kept: float, seed: int = 0) -> tuple[Residual, Residual]:
    """A model with a structured misfit (excess 0.5 per sample in current and lift), and a
    candidate that keeps ``kept`` of that misfit's amplitude; the same noise in both."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 20.0, N)
    s = np.sin(t)                       # mean square 0.5
    nc, nx = rng.standard_normal(N), rng.standard_normal(N)
    before = _residual([nc + s], [nx + s])
    after = _residual([nc + kept * s], [nx + kept * s])
    return before, after


def test_misfit_share_is_the_removed_part_of_the_excess_above_the_noise():
    ones = np.ones(N)
    before = _residual([np.sqrt(2.0) * ones], [np.sqrt(1.5) * ones])
    after = _residual([np.sqrt(1.75) * ones], [np.sqrt(1.5) * ones])
    assert excess(before) == pytest.approx((N, 0.5 * N))
    share = misfit_share(before, after)
    assert share.current == pytest.approx(0.25)
    assert share.lift == pytest.approx(0.0)
    assert share.total == pytest.approx(0.25 / 1.5)
    # current-only data: no lift share; a model at the noise: nothing to share
    assert misfit_share(_residual([np.sqrt(2.0) * ones]), _residual([ones])).lift is None
    assert np.isnan(misfit_share(_residual([ones]), _residual([0.9 * ones])).total)


def test_verdict_rejects_a_significant_gain_that_explains_little():
    """Effect-free #1 of the foreign benchmark: impact_law passed gain, noise test and BIC but
    removed ~25 % of the misfit; real effects removed 60-100 %."""
    opts = CandidateOptions()
    quarter = MisfitShare(0.25, 0.27, 0.22)
    partial = verdict(0.10, 1e-9, -80.0, quarter, opts, at_best_fit=True)
    assert not partial.ok and partial.partial
    assert "removes only 25 % of the held-out misfit above the noise" in partial.reason
    assert "current 27 %, lift 22 %" in partial.reason and "something else" in partial.reason
    real = verdict(0.10, 1e-9, -80.0, MisfitShare(0.8, 0.6, 0.9), opts, at_best_fit=True)
    assert real.ok and not real.partial and "removes 80 %" in real.reason
    # a screening fit's share is reported, not judged (it can be far below the best fit's)
    screened = verdict(0.10, 1e-9, -80.0, quarter, opts, at_best_fit=False)
    assert screened.ok and "removes 25 %" in screened.reason
    # the earlier tests still come first, and a failure there is not "partial"
    weak = verdict(0.01, 1e-9, -80.0, quarter, opts, at_best_fit=True)
    assert not weak.ok and not weak.partial and "below the 5 % needed" in weak.reason
    assert 0.25 < MIN_MISFIT_SHARE < 0.32


def _candidate(before: Residual, after: Residual, **kw) -> CandidateResult:
    share = misfit_share(before, after)
    fields = dict(name="impact_law", round=1, strength=1.0, ci95=(0.5, 1.5), unit="1",
                  key_params=(), score=0.1, train_sse=0.9 * before.sse, val_sse=after.sse,
                  val_gain=1.0 - after.sse / before.sse, noise_z=10.0, noise_p=1e-9, dm_stat=5.0,
                  dm_p=1e-6, delta_bic=-50.0, delta_aic=-52.0, misfit_share=share.total,
                  misfit_share_current=share.current, misfit_share_lift=share.lift,
                  fit=SimpleNamespace(sse=0.9 * before.sse, n_obs=2 * N, n_eff=N),
                  val_residual=after)
    return CandidateResult(**(fields | kw))


@pytest.mark.parametrize("kept, added", [(0.866, False), (0.3, True)])
def test_accept_rejudge_and_compare_apply_the_same_rule(kept, added):
    """A quarter of the misfit removed (amplitude x0.866): significant, passes the screening
    (accept, rejudge) but is not added at its best fit (compare); most of it removed (x0.3):
    passes all three."""
    before, after = _model_error(kept)
    c = _candidate(before, after)
    current = SimpleNamespace(sse=before.sse, n_obs=2 * N, n_eff=N)
    with_state = SimpleNamespace(fit=SimpleNamespace(sse=0.9 * before.sse, n_obs=2 * N, n_eff=N),
                                 val_residual=after)
    without_state = SimpleNamespace(fit=current, val_residual=before)
    opts = CandidateOptions()
    screens = [accept(c, opts), rejudge(c, current, before, opts)]
    assert all(v.ok and not v.partial for v in screens), [v.reason for v in screens]
    share = misfit_share(before, after).total
    assert all(f"removes {100 * share:.0f} %" in v.reason for v in screens)
    final = compare(with_state, without_state, 1, opts)
    assert final.ok is added and final.partial is not added, final.reason
    # without the share rule the quarter-explaining candidate would be added
    assert compare(with_state, without_state, 1, CandidateOptions(min_misfit_share=0.0)).ok


def test_a_partial_candidate_keeps_the_result_unexplained():
    before, after = _model_error(0.866)
    small = _candidate(before, after, name="flux_leakage", misfit_share=0.1, partial=True)
    with_state = SimpleNamespace(fit=SimpleNamespace(sse=0.9 * before.sse, n_obs=2 * N, n_eff=N),
                                 val_residual=after)
    without_state = SimpleNamespace(fit=SimpleNamespace(sse=before.sse, n_obs=2 * N, n_eff=N),
                                    val_residual=before)
    big = _candidate(before, after, partial=True,
                     reason=compare(with_state, without_state, 1, CandidateOptions()).reason)
    other = _candidate(before, after, name="hysteresis", misfit_share=0.9, partial=False)
    best = best_partial([small, big, other])
    assert best is big and best_partial([other]) is None
    # a residual the diagnosis calls white is still unexplained when a candidate explains part
    diag = SimpleNamespace(current_ratio=1.32, lift_ratio=1.19, structured=False)
    assert unexplained_reason(diag, []) == ""
    why = unexplained_reason(diag, [], best)
    assert "best partial one, impact_law" in why and "something else" in why
