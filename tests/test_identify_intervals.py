"""The loop's 95 % intervals mean what they say (issue 10, "intervals that mean what they say").

Two truths the model does not share:

- a linear fit whose error has a per-event offset (an error that is
  systematic within an event and independent between events, like a model
  error that follows each event's operating point): the residual's
  autocorrelation, measured per event with the event's mean removed, does not
  see it, so the old n / n_eff inflation does not help; the cluster sandwich
  over events does;
- the independent truth injector of ``tests/truth_injector`` (its own
  solve_ivp model, Froehlich-Kennelly steel, its own geometry): the fitted
  coil turns and mechanics trade off against the magnetic geometry the model
  holds at the default injector's, which only the consider covariance of the
  held parameters carries into the intervals.

Each test also computes the old intervals (s^2 (J^T J)^-1 x n / n_eff, normal
quantile) and shows they fail on the same data.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

import truth_injector
from bench_tool.identify.fit import (CONSIDER_METHOD, INTERVAL_METHOD, MIN_CLUSTERS, Z95, Residual,
                                     cluster_covariance, covariance, parameter_covariance)
from bench_tool.identify.metrics import effective_n_pooled
from bench_tool.identify.pipeline import IdentifyOptions, identify
from scripts_module import load_script



def _old_se(J: np.ndarray, res: Residual) -> np.ndarray:
    """The intervals before issue 10's fix: white-noise covariance inflated by n / n_eff."""
    r = res.vector()
    n, k = J.shape
    n_eff = min(effective_n_pooled(res.segments()), float(n))
    return np.sqrt(np.diag(covariance(J, float(r @ r) / (n - k), n / n_eff)))


def _offset_fit(rng: np.random.Generator, events: int = 12, samples: int = 150):
    """y = a + b t + u_event + white noise (unit sd), fitted as a + b t: (estimate - truth,
    Jacobian, residual by event)."""
    t = np.linspace(0.0, 1.0, samples)
    X = np.vstack([np.column_stack([np.ones(samples), t])] * events)
    y = X @ np.array([1.0, 2.0]) + np.repeat(rng.normal(0.0, 0.5, events), samples) \
        + rng.normal(0.0, 1.0, events * samples)
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = (X @ beta - y).reshape(events, samples)
    res = Residual(current=list(r), lift=[np.zeros(0)] * events, predictions=[])
    return beta - np.array([1.0, 2.0]), X, res


def test_cluster_sandwich_covers_a_per_event_error_the_old_intervals_miss():
    rng = np.random.default_rng(7)
    hits_new, hits_old, reps = 0, 0, 300
    for _ in range(reps):
        err, J, res = _offset_fit(rng)
        cov, q, method = parameter_covariance(J, res)
        assert method == INTERVAL_METHOD
        assert q == stats.t.ppf(0.975, 12 - 1)
        hits_new += abs(err[0]) <= q * math.sqrt(cov[0, 0])
        hits_old += abs(err[0]) <= Z95 * _old_se(J, res)[0]
    # the intercept absorbs the mean of 12 offsets: sd 0.5 / sqrt(12) = 0.14, the white
    # noise alone gives 0.023 -- the old intervals are ~6x too narrow
    assert hits_new / reps >= 0.90
    assert hits_old / reps < 0.5


def test_cluster_covariance_is_the_delete_one_event_jackknife():
    """For a linear model the CR3 covariance equals (G-1)/G sum_g (b_(-g) - b)(b_(-g) - b)^T
    of the refits without event g (the jackknife about the full estimate)."""
    rng = np.random.default_rng(11)
    _, X, res = _offset_fit(rng, events=6, samples=40)
    X = X * rng.uniform(0.5, 2.0, X.shape)       # unequal leverage between events
    y = X @ np.array([1.0, 2.0]) + np.repeat(rng.normal(0, 0.5, 6), 40) + rng.normal(0, 1, 240)
    beta = np.linalg.lstsq(X, y, rcond=None)[0]
    groups = np.repeat(np.arange(6), 40)
    deltas = [np.linalg.lstsq(X[groups != g], y[groups != g], rcond=None)[0] - beta
              for g in range(6)]
    jack = 5 / 6 * sum(np.outer(d, d) for d in deltas)
    assert np.allclose(cluster_covariance(X, X @ beta - y, groups), jack, rtol=1e-9)


def test_few_events_fall_back_to_the_classical_covariance():
    rng = np.random.default_rng(3)
    _, J, res = _offset_fit(rng, events=MIN_CLUSTERS - 1)
    cov, q, method = parameter_covariance(J, res)
    assert q == Z95 and method != INTERVAL_METHOD
    assert np.allclose(np.sqrt(np.diag(cov)), _old_se(J, res))


def _bench():
    """``scripts/bench_identify.py`` as a module (its SHARED map and its event grid)."""
    return load_script("bench_identify")


def test_intervals_cover_the_independent_truth_where_the_old_ones_did_not(tmp_path):
    """Effect-free injector #0 of ``bench_identify.py --foreign``: 12 events, 5 mA / 1 um,
    through the loop without candidate effects, the events built as the benchmark builds them."""
    bench = _bench()
    inj = truth_injector.draw_injector(0, sense_stage=False).injector
    specs = [bench._on_grid(s) for s in truth_injector.draw_events(inj, 12, 0)]
    path = tmp_path / "case0.csv"
    truth_injector.write_case(path, inj, specs, 0, traces=truth_injector.simulate_events(inj, specs))
    # no candidate effects: the intervals of the paper's model are the subject (and the
    # effect search would triple the CPU time)
    r = identify([path], options=IdentifyOptions(progress=False, candidates=()))
    f, sp = r.after.fit, r.after.space
    truth = {n: getattr(getattr(inj, g), a) for n, (g, a) in bench.SHARED.items()}
    names = [n for n in f.names if n in truth and n in f.ci95]
    assert len(names) >= 8
    old = _old_se(f.jac, f.residual)
    old_ci = {}
    for j, name in enumerate(f.names):
        spec = sp.specs[name]
        lo, hi = spec.from_z(f.x[j] - Z95 * old[j]), spec.from_z(f.x[j] + Z95 * old[j])
        old_ci[name] = (min(lo, hi), max(lo, hi))
    old_hits = {n: old_ci[n][0] <= truth[n] <= old_ci[n][1] for n in names}
    new_hits = {n: f.ci95[n][0] <= truth[n] <= f.ci95[n][1] for n in names}
    assert sum(old_hits.values()) <= len(names) - 2, old_hits
    assert sum(new_hits.values()) >= 0.9 * len(names), new_hits
    # the coil turns trade off against the held geometry: the old interval excluded the
    # truth (it is 40 % off), the new one says how little the data fix it
    assert not old_hits["coil.n_turns"] and new_hits["coil.n_turns"]
    assert "magnetic.l_core_m" in f.considered
    # not so wide that they say nothing: the stroke and the resistance, which the data fix
    # directly, stay within 1 %; the median stays under 50 % of the value
    half = {n: (f.ci95[n][1] - f.ci95[n][0]) / 2 / abs(f.values[n]) for n in names}
    assert half["mechanics.stroke_m"] < 0.01 and half["coil.r20_ohm"] < 0.01, half
    assert np.median(list(half.values())) < 0.5, half
    # the report says which intervals these are
    d = r.to_dict()
    assert d["fit"]["after"]["interval_method"] == f"{INTERVAL_METHOD}, {CONSIDER_METHOD}"
    assert any(n.startswith(INTERVAL_METHOD) for n in d["notes"])
