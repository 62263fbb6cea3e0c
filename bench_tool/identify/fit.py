"""Least-squares fit of the model to measured events (scipy.optimize.least_squares).

The residual is the model minus the measurement at every sample, current in
units of its noise level and, where recorded, lift in units of its noise
level, so both channels count by their information. Free parameters are in
the natural units of :mod:`.model` (relative for positive parameters), so
``x_scale = 1`` is the right scaling and a finite-difference step of 1e-3 is
0.1 % of each parameter.

The Jacobian is a forward difference computed as one batch of simulations
(all parameter perturbations times all events, on both cores).

Confidence intervals (:data:`INTERVAL_METHOD`) do not assume white residuals
or a model of the truth's structure; both were measured to fail on injectors
the model does not share code with (coverage 27 % of 59 with the classical
s^2 (J^T J)^-1 inflated by n / n_eff):

1. **Delete-one-event jackknife, linearised** (:func:`cluster_covariance`):
   the CR3 cluster-robust sandwich with the events as clusters,
   cov = (G-1)/G A (sum_g t_g t_g^T) A, A = (J^T J)^-1, t_g = (I - M_g A)^-1 s_g,
   s_g = J_g^T r_g the score of event g and M_g = J_g^T J_g its information.
   A (I - M_g A)^-1 s_g is exactly the change of the Gauss-Newton estimate
   when event g is left out, so this is the jackknife over events without
   the refits (Bell & McCaffrey 2002, Survey Methodology 28(2); Cameron &
   Miller 2015, J. Human Resources 50(2), Sec. VI.B; White 1982 for a
   misspecified model). Events are independent records; a residual
   correlated within an event (model error follows the bounce pattern) enters
   through the score sums, with no assumption on its autocorrelation, and an
   event that alone pulls a parameter widens its interval (the plain CR1
   sandwich, statsmodels' ``cov_cluster``, was measured to cover 42 % of 53
   against 73 % for this one). The quantile is Student's t with G - 1
   degrees of freedom (Cameron & Miller's advice for few clusters). With
   fewer than :data:`MIN_CLUSTERS` events: s^2 (J^T J)^-1 inflated by
   n / n_eff (n_eff the number of independent residual samples) and the
   normal quantile.
2. **Consider covariance of the held parameters** (:func:`consider`; Schmidt's
   "consider" analysis, Tapley, Schutz & Born 2004, *Statistical Orbit
   Determination*, Sec. 6.6): a parameter the fit holds (the magnetic
   geometry the model does not free, one screened out as unidentifiable) is
   known only to within its box, taken as +-2 standard deviations in natural
   units. The estimate's sensitivity to it, S = -(J^T J)^-1 J^T J_c, adds
   S P_c S^T. Without it a fitted parameter that trades off against held
   geometry (the coil turns against the held path lengths and areas) got
   an interval of +-0.02 % around a value 40 % off.

The loop calls :func:`consider` for the models it reports; a fit alone
(candidate tests, controls) carries only the sandwich.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy import stats
from scipy.optimize import least_squares

from .blas import single_threaded_blas
from .evaluate import Prediction, predict_many
from .events import EventSetup
from .metrics import effective_n_pooled
from .model import ModelSpace

FD_STEP = 1e-3
Z95 = 1.959963984540054
#: Fewer events than this: no jackknife over events (too few to estimate the score variance).
MIN_CLUSTERS = 4
#: A held parameter's box is this many standard deviations wide (+-2 sd: a 95 % prior range).
BOX_SDS = 4.0
#: What the notes and the JSON say about the intervals.
INTERVAL_METHOD = ("95 % intervals: delete-one-event jackknife (CR3 cluster-robust sandwich, "
                   "linearised), Student's t with events - 1 degrees of freedom")
INTERVAL_METHOD_FEW = ("95 % intervals: s^2 (J^T J)^-1 inflated by n / n_eff of the residual's "
                       "autocorrelation (fewer than 4 events: no jackknife over events), normal "
                       "quantile")
#: What :func:`consider` adds to the method.
CONSIDER_METHOD = "plus the consider covariance of the held parameters (each known to +-2 sd = its box)"


@dataclass(frozen=True)
class Weights:
    """Noise levels that normalise the residual: current [A], lift [m]."""

    sigma_i_A: float
    sigma_x_m: float


@dataclass
class Residual:
    """Normalised residual of one model at a set of events, by event and channel."""

    current: list[np.ndarray]          #: per event, (model - measured) / sigma_i over used samples
    lift: list[np.ndarray]             #: per event, (model - measured) / sigma_x (may be empty)
    predictions: list[Prediction]

    def vector(self) -> np.ndarray:
        parts = [p for pair in zip(self.current, self.lift, strict=False) for p in pair]
        return np.concatenate(parts) if parts else np.zeros(0)

    def groups(self) -> np.ndarray:
        """The event index of every element of :meth:`vector` (the clusters of the sandwich)."""
        sizes = [c.size + l.size for c, l in zip(self.current, self.lift, strict=False)]
        return np.repeat(np.arange(len(sizes)), sizes).astype(int)

    def segments(self) -> list[np.ndarray]:
        return [s for s in self.current + self.lift if s.size]

    @property
    def sse(self) -> float:
        v = self.vector()
        return float(v @ v)

    @property
    def n(self) -> int:
        return int(self.vector().size)


class Objective:
    """Residuals of a model space at a set of events.

    ``masks[e]`` (optional) selects the samples of event e that count (for a
    time-split validation of a single record); ``lift_masks[e]`` further
    restricts the lift samples (for a first fit stage without the later
    bounces).
    """

    def __init__(self, space: ModelSpace, setups: Sequence[EventSetup], weights: Weights,
                 use_lift: bool = True, masks: Sequence[np.ndarray] | None = None,
                 lift_masks: Sequence[np.ndarray] | None = None):
        self.space = space
        self.setups = list(setups)
        self.weights = weights
        self.use_lift = use_lift
        self.masks = list(masks) if masks is not None else [np.ones(s.t_s.size, bool)
                                                            for s in self.setups]
        self.lift_masks = list(lift_masks) if lift_masks is not None else None

    def with_lift_masks(self, lift_masks: Sequence[np.ndarray] | None) -> "Objective":
        """The same objective with other lift masks (same space object)."""
        return Objective(self.space, self.setups, self.weights, self.use_lift, self.masks,
                         lift_masks)

    def residual(self, preds: Sequence[Prediction]) -> Residual:
        cur, lift = [], []
        w = self.weights
        for e, (s, p, m) in enumerate(zip(self.setups, preds, self.masks, strict=False)):
            cur.append((p.i_A[m] - s.i_A[m]) / w.sigma_i_A)
            if self.use_lift and s.lift_m is not None:
                lm = m & s.lift_mask
                if self.lift_masks is not None:
                    lm = lm & self.lift_masks[e]
                lift.append((p.lift_m[lm] - s.lift_m[lm]) / w.sigma_x_m)
            else:
                lift.append(np.zeros(0))
        return Residual(cur, lift, list(preds))

    def residuals(self, value_sets: Sequence[Mapping[str, float]]) -> list[Residual]:
        preds = predict_many(self.space, value_sets, self.setups)
        return [self.residual(p) for p in preds]

    def at(self, values: Mapping[str, float] | None = None) -> Residual:
        return self.residuals([self.space.values if values is None else values])[0]


@dataclass
class FitResult:
    """Outcome of a fit, in the spirit of ``scipy.optimize.OptimizeResult``.

    ``x`` are the free parameters in natural units, ``values`` the full set of
    physical values, ``ci95`` the 95 % interval of each free parameter
    [physical unit], ``se_rel`` its standard error in natural units (relative
    for log parameters).
    """

    names: tuple[str, ...]
    x: np.ndarray
    values: dict[str, float]
    cost: float
    fun: np.ndarray
    jac: np.ndarray
    success: bool
    status: int
    message: str
    nfev: int
    njev: int
    n_obs: int
    n_eff: float
    s2: float
    cov: np.ndarray
    se_rel: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    aic: float
    bic: float
    wall_s: float
    residual: Residual | None = field(default=None, repr=False)
    #: how ``cov`` was computed (:data:`INTERVAL_METHOD` or :data:`INTERVAL_METHOD_FEW`)
    interval_method: str = ""
    #: the quantile of the 95 % intervals (t with events - 1 dof, or normal)
    quantile: float = Z95
    #: held parameters whose uncertainty is in ``cov`` (:func:`consider`)
    considered: tuple[str, ...] = ()
    #: after :func:`consider`: the standard errors from the data alone (what the data
    #: cannot fix, whatever the held parameters are), else empty
    se_data: dict[str, float] = field(default_factory=dict)

    @property
    def sse(self) -> float:
        return 2.0 * self.cost

    @property
    def sse_per_sample(self) -> float:
        """SSE per observation: noise-normalised residuals give ~1 at the noise level."""
        return self.sse / max(self.n_obs, 1)


class Progress:
    """Progress bar of fits (rich), on stderr; silent when ``enabled`` is False."""

    def __init__(self, enabled: bool = True, console=None):
        self.enabled = enabled
        self._progress = None
        self._task = None
        self._console = console

    def __enter__(self) -> "Progress":
        if self.enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress,
                                       TextColumn, TimeElapsedColumn)
            console = self._console or Console(stderr=True)
            self._progress = RichProgress(TextColumn("{task.description}"), BarColumn(),
                                          MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                                          TimeElapsedColumn(), console=console, transient=False)
            self._progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
            self._progress = None

    def start(self, description: str, total: int) -> None:
        if self._progress is not None:
            self._task = self._progress.add_task(description, total=total, info="")

    def update(self, done: int, info: str = "") -> None:
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, completed=done, info=info)

    def finish(self, info: str = "") -> None:
        if self._progress is not None and self._task is not None:
            task = self._progress.tasks[-1]
            self._progress.update(self._task, completed=task.total, info=info)
            self._task = None


def jacobian(objective: Objective, names: Sequence[str], values: Mapping[str, float],
             base: Residual | None = None, step: float = FD_STEP) -> tuple[np.ndarray, Residual]:
    """Forward-difference Jacobian of the normalised residual w.r.t. ``names`` (natural units)."""
    space = objective.space
    z0 = space.z_of(names, values)
    lo, hi = space.bounds(names)
    sets, steps = [], []
    for j in range(len(names)):
        h = step if z0[j] + step <= hi[j] else -step
        z = z0.copy()
        z[j] += h
        sets.append(space.values_from_z(names, z) | {n: v for n, v in values.items()
                                                     if n not in names})
        steps.append(h)
    if base is None:
        sets.append(dict(values))
    res = objective.residuals(sets)
    if base is None:
        base = res.pop()
    r0 = base.vector()
    J = np.empty((r0.size, len(names)))
    for j, (r, h) in enumerate(zip(res, steps, strict=False)):
        J[:, j] = (r.vector() - r0) / h
    return J, base


def covariance(J: np.ndarray, s2: float, inflation: float) -> np.ndarray:
    """s^2 (J^T J)^-1 * inflation, by pseudo-inverse (rank-deficient J gives large variances)."""
    JtJ = J.T @ J
    try:
        inv = np.linalg.pinv(JtJ, rcond=1e-12, hermitian=True)
    except np.linalg.LinAlgError:
        inv = np.full_like(JtJ, np.inf)
    return inv * s2 * inflation


def cluster_covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """CR3 cluster-robust covariance = the linearised delete-one-cluster jackknife (module
    docstring, item 1). A cluster that alone fixes a direction (I - M_g A singular) makes
    the covariance infinite: without it the data do not fix the parameters.

    :param J: Jacobian of the residual (n x k, natural units)
    :param r: the residual at the optimum (n)
    :param groups: cluster (event) index of every residual element (n, int)
    """
    k = J.shape[1]
    bread = np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True)
    labels = np.unique(groups)
    scores = np.empty((labels.size, k))
    for row, g in enumerate(labels):
        Jg = J[groups == g]
        try:
            scores[row] = np.linalg.solve(np.eye(k) - (Jg.T @ Jg) @ bread, Jg.T @ r[groups == g])
        except np.linalg.LinAlgError:
            return np.full((k, k), np.inf)
    g_n = labels.size
    return (g_n - 1) / g_n * bread @ (scores.T @ scores) @ bread


def parameter_covariance(J: np.ndarray, res: Residual) -> tuple[np.ndarray, float, str]:
    """(covariance in natural units, quantile of the 95 % interval, method) of a fit (module
    docstring): the jackknife over events (CR3), or the classical covariance
    inflated by n / n_eff with fewer than :data:`MIN_CLUSTERS` events."""
    r = res.vector()
    n, k = J.shape
    groups = res.groups()
    n_groups = int(np.unique(groups).size) if n else 0
    if n_groups >= MIN_CLUSTERS and n > k:
        return (cluster_covariance(J, r, groups), float(stats.t.ppf(0.975, n_groups - 1)),
                INTERVAL_METHOD)
    n_eff = min(effective_n_pooled(res.segments()), float(n))
    s2 = float(r @ r) / max(n - k, 1)
    return covariance(J, s2, n / max(n_eff, 1.0)), Z95, INTERVAL_METHOD_FEW


def interval_table(space: ModelSpace, names: Sequence[str], z: np.ndarray, se: np.ndarray,
                   quantile: float) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """(95 % interval [physical unit], standard error [natural units]) of each parameter."""
    ci, se_rel = {}, {}
    for j, name in enumerate(names):
        spec = space.specs[name]
        a, b = spec.from_z(z[j] - quantile * se[j]), spec.from_z(z[j] + quantile * se[j])
        if not spec.log:
            a = max(a, spec.lo) if spec.lo == 0 else a
        ci[name] = (float(min(a, b)), float(max(a, b)))
        se_rel[name] = float(se[j])
    return ci, se_rel


def held_parameters(space: ModelSpace, result: FitResult) -> list[str]:
    """The parameters of ``space`` that ``result`` holds (effects are never held: they are
    free once in the model)."""
    return [n for n in space.specs if n not in result.names and not n.startswith("effect.")]


def consider(objective: Objective, result: FitResult, held: Sequence[str] | None = None) -> FitResult:
    """``result`` with the consider covariance of the held parameters added (module docstring,
    item 2): every held parameter ``h`` is known to within its box (+-2 sd,
    :data:`BOX_SDS`), and the estimate moves by S = -(J^T J)^-1 J^T J_h per unit of it.
    Parameters without an interval (on a bound) keep none. Costs one batch of simulations
    (one per held parameter)."""
    space = objective.space
    held = [h for h in (held_parameters(space, result) if held is None else held)
            if h in space.specs and h not in result.names]
    if not held or not result.names or result.residual is None:
        return result
    Jc, _ = jacobian(objective, held, result.values, result.residual)
    sd = np.array([(b - a) / BOX_SDS for a, b in (space.specs[h].z_bounds() for h in held)])
    J = result.jac
    S = -np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True) @ (J.T @ Jc)
    cov = result.cov + (S * sd ** 2) @ S.T
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ci, se_rel = interval_table(space, result.names, result.x, se, result.quantile)
    keep = set(result.ci95)
    used = tuple(h for h, col in zip(held, Jc.T, strict=False) if np.any(col))
    return dataclasses.replace(result, cov=cov, ci95={n: v for n, v in ci.items() if n in keep},
                               se_rel={n: v for n, v in se_rel.items() if n in keep},
                               considered=used, se_data=dict(result.se_rel),
                               interval_method=f"{result.interval_method}, {CONSIDER_METHOD}")


def information_criteria(sse: float, n: int, n_eff: float, k: int) -> tuple[float, float]:
    """(AIC, BIC) of a least-squares fit with k parameters, the likelihood scaled to n_eff."""
    if n <= 0 or sse <= 0:
        return math.nan, math.nan
    ll = n_eff * math.log(sse / n)
    return ll + 2 * k, ll + k * math.log(max(n_eff, 2.0))


def identifiable(J: np.ndarray, names: Sequence[str], max_se: float = 0.05) -> tuple[list[str], dict[str, float]]:
    """Drop, one at a time, the parameter with the largest standard error while it exceeds ``max_se``.

    Standard errors are in natural units with unit noise (the residual is in
    noise units), i.e. how well noise alone would let the data fix each
    parameter given the others. Returns (kept names, dropped name -> se).
    """
    keep = list(range(len(names)))
    dropped: dict[str, float] = {}
    while keep:
        sub = J[:, keep]
        cov = covariance(sub, 1.0, 1.0)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        col_norm = np.linalg.norm(sub, axis=0)
        se = np.where(col_norm > 0, se, np.inf)
        worst = int(np.argmax(se))
        if not se[worst] > max_se:
            break
        dropped[names[keep[worst]]] = float(se[worst])
        keep.pop(worst)
    return [names[k] for k in keep], dropped


def weak_directions(J: np.ndarray, names: Sequence[str], max_se: float = 1.0,
                    share: float = 0.2) -> list[tuple[float, dict[str, float]]]:
    """Parameter combinations the data cannot fix: right singular vectors of the
    noise-normalised Jacobian whose standard error (1 / singular value, natural units,
    unit noise) exceeds ``max_se``, as (se, {name: weight}) with the names whose squared
    weight is at least ``share``. An empty list: every combination is fixed to better
    than ``max_se`` by noise alone."""
    if J.size == 0:
        return []
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    out = []
    for k, s in enumerate(sv):
        se = math.inf if s <= 0 else 1.0 / s
        if se > max_se:
            v = vt[k]
            out.append((se, {n: float(w) for n, w in zip(names, v, strict=False) if w * w >= share}))
    return out


def fit(objective: Objective, names: Sequence[str], start: Mapping[str, float] | None = None,
        max_iter: int = 30, progress: Progress | None = None, label: str = "fit",
        ftol: float = 1e-6, xtol: float = 1e-6, initial_step: float = 0.05) -> FitResult:
    """Fit the free parameters ``names`` by least squares; the rest stay at ``start``.

    The solver works on u = (z - z_start) / ``initial_step``: least_squares'
    trust region starts at |u| = 1 when u0 = 0, so the first steps change the
    parameters by at most ``initial_step`` (5 %) in natural units. Left at
    its default (a radius of |z0|, or 1 = a factor e), the first step from a
    prior 3 % off the truth was measured to jump into the basin of a wrong
    bounce pattern (damping 2.7x too high) and stay there.
    """
    t0 = time.perf_counter()
    space = objective.space
    names = tuple(names)
    values0 = dict(space.values if start is None else start)
    z0 = space.z_of(names, values0)
    lo, hi = space.bounds(names)
    # Start strictly inside the bounds: least_squares' trf sizes its first trust
    # region from the distance to the bounds, and a start on a bound (a baseline
    # parameter that ran into its limit) gave a radius of 1e-5 and a fit that
    # stopped after one step.
    margin = np.minimum(1e-3, (hi - lo) / 10)
    z0 = np.clip(z0, lo + margin, hi - margin)
    fixed = {n: v for n, v in values0.items() if n not in names}
    cache: dict[bytes, Residual] = {}
    counters = {"nfev": 0, "njev": 0, "best": math.inf}

    def values_of(z: np.ndarray) -> dict[str, float]:
        return space.values_from_z(names, z) | fixed

    def res_of(z: np.ndarray) -> Residual:
        key = np.asarray(z, float).tobytes()
        got = cache.get(key)
        if got is None:
            got = objective.residuals([values_of(z)])[0]
            if len(cache) > 8:
                cache.clear()
            cache[key] = got
            counters["nfev"] += 1
            counters["best"] = min(counters["best"], 0.5 * got.sse)
        return got

    def fun(z: np.ndarray) -> np.ndarray:
        return res_of(z).vector()

    def jac(z: np.ndarray) -> np.ndarray:
        base = res_of(z)
        J, _ = jacobian(objective, names, values_of(z), base)
        counters["njev"] += 1
        if progress is not None:
            n_sse = counters["best"] * 2 / max(base.n, 1)
            progress.update(counters["njev"], f"SSE/n {n_sse:.4g}")
        return J

    if progress is not None:
        progress.start(label, max_iter)
    if names:
        rho = float(initial_step)
        with single_threaded_blas():
            sol = least_squares(lambda u: fun(z0 + rho * u), np.zeros(len(names)),
                                jac=lambda u: rho * jac(z0 + rho * u),
                                bounds=((lo - z0) / rho, (hi - z0) / rho), method="trf",
                                x_scale=1.0, max_nfev=max_iter, ftol=ftol, xtol=xtol, gtol=1e-8)
        z = np.clip(z0 + rho * sol.x, lo, hi)
        success, status, message = bool(sol.success), int(sol.status), str(sol.message)
    else:
        z, success, status, message = z0, True, 0, "no free parameters"
    values = values_of(z)
    res = res_of(z)
    if names:
        J, _ = jacobian(objective, names, values, res)
        counters["njev"] += 1
    else:
        J = np.zeros((res.n, 0))
    r = res.vector()
    n, k = r.size, len(names)
    sse = float(r @ r)
    n_eff = min(effective_n_pooled(res.segments()), float(n))
    s2 = sse / max(n - k, 1)
    if k:
        cov, quantile, method = parameter_covariance(J, res)
    else:
        cov, quantile, method = np.zeros((0, 0)), Z95, ""
    se = np.sqrt(np.maximum(np.diag(cov), 0.0)) if k else np.zeros(0)
    ci, se_rel = interval_table(space, names, z, se, quantile)
    aic, bic = information_criteria(sse, n, n_eff, k)
    if progress is not None:
        progress.finish(f"SSE/n {sse / max(n, 1):.4g}")
    return FitResult(names=names, x=np.asarray(z), values=values, cost=0.5 * sse, fun=r, jac=J,
                     success=success, status=status, message=message, nfev=counters["nfev"],
                     njev=counters["njev"], n_obs=n, n_eff=n_eff, s2=s2, cov=cov, se_rel=se_rel,
                     ci95=ci, aic=aic, bic=bic, wall_s=time.perf_counter() - t0, residual=res,
                     interval_method=method, quantile=quantile)
