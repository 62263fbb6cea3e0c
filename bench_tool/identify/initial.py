"""Start values and boxes from the data, not from the default injector.

What the records give directly, in this order (each step uses the ones before):

1. **Coil resistance** R(T): the recorded coil voltage over the settled
   current at the end of a supply phase, referred to ``t_ref`` with the
   copper law and the recorded coil temperature (median over events).
2. **Stroke**: the median lift on the upper-stop plateau (where lift is
   recorded).
3. **Flux linkage** psi(t) = integral of (u - R i) dt, and the psi-i points
   at the closed stop (before the needle moves) and at the open stop (held
   open at the end of the main pulse): a static least-squares fit of the
   magnetic circuit (turns, pole area, residual gap, the core's B-H
   parameters) to them, the way solenoids are characterised by their psi-i
   curves. Without lift, the closed points are the rise before the first
   current peak (the back-EMF of the moving needle makes it) and the open
   points the end of the main pulse; the stroke stays at its prior then.
4. **Forces at the release instants** (with lift): the magnetic force
   phi^2 / (2 mu_0 A_gap) when the needle leaves the seat equals preload +
   gas force (a regression on the gas pressure over the events gives both);
   when it leaves the pole after switch-off it equals the spring force at
   full stroke plus those (gives the spring rate).

:func:`initialise` applies them to a :class:`~.model.ModelSpace` (values and
boxes, see :data:`WIDE_BOXES`) and returns notes saying what came from where.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares

from ecu_emulator.plant.materials import MU_0
from ecu_emulator.plant.parameters import COPPER_T0_C

from .events import EventSetup
from .fit import Objective, Weights
from .model import J_SAT_MAX_T, KNEE, ModelSpace

#: Physical boxes [unit] of the injector model's parameters, wide enough for any
#: solenoid injector (the fit starts from the data's values inside them).
WIDE_BOXES = {
    "coil.n_turns": (10.0, 1e4),
    "magnetic.core.mu_r": (20.0, 1e5),
    "magnetic.core.j_sat_T": (0.3, J_SAT_MAX_T),
    "magnetic.a_gap_m2": (1e-6, 2e-3),
    "magnetic.g_residual_m": (1e-6, 2e-3),
    "mechanics.mass_kg": (2e-4, 0.2),
    "mechanics.k_spring_N_per_m": (10.0, 5e5),
    "mechanics.f_preload_N": (0.01, 200.0),
    "mechanics.k_damping_Ns_per_m": (1e-3, 100.0),
    "mechanics.k_gas_N_per_bar": (1e-3, 20.0),
}
#: Box of a value measured from the data, as factors on it.
MEASURED_BOX = {"coil.r20_ohm": (0.8, 1.25), "mechanics.stroke_m": (0.85, 1.18)}
#: Box of the stroke when no lift is recorded (factors on the prior).
STROKE_BOX_NO_LIFT = (0.2, 5.0)


@dataclass(frozen=True)
class PsiPoints:
    """Static psi-i points of the training events: flux linkage [Wb], current [A], lift [m]."""

    psi_Wb: np.ndarray
    i_A: np.ndarray
    x_m: np.ndarray
    at_open: np.ndarray        #: True for points at the open stop


# --------------------------------------------------------------------------- 1. resistance


def supply_runs(s: EventSetup) -> list[tuple[int, int]]:
    """Index runs [a, b) of the samples with the supply connected (from the drive pattern)."""
    t = s.t_s
    edges, states = s.pattern.edges(s.sense_stage)
    out = []
    for k, (t0, st) in enumerate(zip(edges, states, strict=False)):
        if st != 1:
            continue
        t1 = edges[k + 1] if k + 1 < edges.size else math.inf
        idx = np.nonzero((t >= t0) & (t < t1))[0]
        if idx.size:
            out.append((int(idx[0]), int(idx[-1]) + 1))
    return out


def settled_resistance(s: EventSetup, mask: np.ndarray) -> float | None:
    """u/i [ohm] over the last 20 % of the longest supply run, if the current has settled."""
    runs = supply_runs(s)
    if not runs:
        return None
    a, b = max(runs, key=lambda r: r[1] - r[0])
    if b - a < 20:
        return None
    tail = np.arange(a + int(0.8 * (b - a)), b)
    tail = tail[mask[tail]]
    if tail.size < 5:
        return None
    i, u, t = s.i_A[tail], s.u_coil_V[tail], s.t_s[tail]
    slope = np.polyfit(t, i, 1)[0] * (s.t_s[b - 1] - s.t_s[a])
    if not (i.mean() > 0 and abs(slope) < 0.01 * i.mean()):
        return None
    return float(u.mean() / i.mean())


def flux_balance_resistance(s: EventSetup) -> float | None:
    """R [ohm] from the flux balance of a whole event: psi_end = integral of (u - R i) dt.

    psi_end is taken as L0 i_end, with the seated inductance L0 = psi / i early in the
    first supply run (where the integral is short and hardly depends on R); without
    a current at the end (no sense stage) psi_end is 0.
    """
    if not s.switch_off or s.drive_voltage is None:
        return None
    on = np.nonzero(s.t_s >= 0)[0]
    t, i = s.t_s[on], s.i_A[on]
    _, uv = s.drive_voltage
    dt = np.diff(t)
    int_u = float(np.sum(uv[:dt.size] * dt))
    int_i = float(np.sum(0.5 * (i[1:] + i[:-1]) * dt))
    if not int_i > 0:
        return None
    i_end = float(np.median(i[-max(5, i.size // 50):]))
    r = int_u / int_i
    if i_end > 0.02 * i.max():
        k = int(np.argmax(i > 0.2 * i.max()))
        for _ in range(3):
            psi_k = float(np.sum(uv[:k] * dt[:k]) - r * np.sum(0.5 * (i[1:k + 1] + i[:k]) * dt[:k]))
            l0 = psi_k / i[k] if i[k] > 0 else 0.0
            r = (int_u - l0 * i_end) / int_i
    return r if r > 0 else None


def r20_from_data(setups: Sequence[EventSetup], masks: Sequence[np.ndarray],
                  t_ref_C: float) -> float | None:
    """Coil resistance at ``t_ref_C`` [ohm] (median over events), or None: from the settled
    u/i where the current settles, else from the flux balance of the event."""
    r20 = []
    for s, m in zip(setups, masks, strict=False):
        r = settled_resistance(s, m)
        if r is None and m.all():
            r = flux_balance_resistance(s)
        if r is not None:
            r20.append(r * (COPPER_T0_C + t_ref_C) / (COPPER_T0_C + s.op.coil_temp_C))
    return float(np.median(r20)) if r20 else None


# --------------------------------------------------------------------------- 2. stroke


def stroke_from_lift(setups: Sequence[EventSetup], masks: Sequence[np.ndarray]) -> float | None:
    """Median lift on the upper-stop plateaus [m] (samples above 97 % of the 99th percentile)."""
    vals = []
    for s, m in zip(setups, masks, strict=False):
        if not s.has_lift:
            continue
        x = s.lift_m[s.lift_mask & m]
        if x.size < 10:
            continue
        top = np.percentile(x, 99)
        plateau = x[x > 0.97 * top]
        if top > 0 and plateau.size >= 5:
            vals.append(float(np.median(plateau)))
    return float(np.median(vals)) if vals else None


# --------------------------------------------------------------------------- 3. flux linkage


def flux_linkage(s: EventSetup, r_ohm: float) -> np.ndarray:
    """psi(t) = integral from 0 of (u - R i) dt [Wb] at the samples (0 before switch-on).

    The voltage is integrated as the voltage-driven model sees it (the interval
    rule of :func:`.events.interval_voltage`: no smearing across switching
    edges), the current by the trapezoid rule.
    """
    t, i = s.t_s, s.i_A
    psi = np.zeros(t.size)
    on = np.nonzero(t >= 0)[0]
    if on.size > 1 and s.drive_voltage is not None:
        _, uv = s.drive_voltage
        tt, ii = t[on], i[on]
        dt = np.diff(tt)
        step = uv[:dt.size] * dt - r_ohm * 0.5 * (ii[1:] + ii[:-1]) * dt
        psi[on] = np.concatenate([[0.0], np.cumsum(step)])
    return psi


def _first_peak(i: np.ndarray, a: int, b: int) -> int:
    """Index of the first local maximum of the (smoothed) current in [a, b), or b - 1."""
    seg = np.convolve(i[a:b], np.ones(5) / 5, mode="same")
    d = np.diff(seg[2:-2])
    down = np.nonzero(d < 0)[0]
    return a + 2 + int(down[0]) if down.size else b - 1


def psi_points(setups: Sequence[EventSetup], masks: Sequence[np.ndarray], r20_ohm: float,
               t_ref_C: float, stroke_m: float, sigma_x_m: float,
               per_event: int = 60) -> PsiPoints | None:
    """psi-i points at the closed and the open stop (see the module docstring)."""
    psis, cur, xs, opn = [], [], [], []
    for s, m in zip(setups, masks, strict=False):
        r = r20_ohm * (COPPER_T0_C + s.op.coil_temp_C) / (COPPER_T0_C + t_ref_C)
        psi = flux_linkage(s, r)
        runs = supply_runs(s)
        if not runs:
            continue
        a0, b0 = runs[0]
        a1, b1 = max(runs, key=lambda q: q[1] - q[0])
        idx = np.arange(s.t_s.size)
        tol = 3 * sigma_x_m + 0.01 * stroke_m
        if s.has_lift:
            x = np.where(s.lift_mask, s.lift_m, np.nan)
            moved = np.nonzero(np.nan_to_num(x, nan=0.0) > tol)[0]
            t_move = moved[0] if moved.size else b0
            closed = (idx >= a0) & (idx < min(t_move, b0)) & (s.i_A > 0.02 * s.i_A.max())
            near_top = np.abs(np.nan_to_num(x, nan=-1.0) - stroke_m) < tol
            opened = (idx >= a1 + (b1 - a1) // 2) & (idx < b1) & near_top
        else:
            peak = _first_peak(s.i_A, a0, b0)
            closed = (idx >= a0) & (idx < a0 + int(0.7 * (peak - a0))) \
                & (s.i_A > 0.02 * s.i_A.max())
            opened = (idx >= a1 + int(0.6 * (b1 - a1))) & (idx < b1)
        for sel, is_open in ((closed & m, False), (opened & m, True)):
            k = np.nonzero(sel)[0]
            if k.size < 3:
                continue
            k = k[np.linspace(0, k.size - 1, min(per_event, k.size)).astype(int)]
            psis.append(psi[k])
            cur.append(s.i_A[k])
            xs.append(np.full(k.size, stroke_m if is_open else 0.0))
            opn.append(np.full(k.size, is_open))
    if not psis:
        return None
    return PsiPoints(np.concatenate(psis), np.concatenate(cur), np.concatenate(xs),
                     np.concatenate(opn))


#: Parameters of the static psi-i fit.
PSI_PARAMETERS = ("coil.n_turns", "magnetic.a_gap_m2", "magnetic.g_residual_m",
                  "magnetic.core.mu_r", "magnetic.core.j_sat_T")


def static_current(space: ModelSpace, values: dict, pts: PsiPoints) -> np.ndarray:
    """Coil current [A] of the static magnetic circuit at the psi-i points (Eqs. 3-7)."""
    params = space.build_params(values)
    mg = params.magnetic
    n = params.coil.n_turns
    phi = pts.psi_Wb / n
    stroke = values.get("mechanics.stroke_m", params.mechanics.stroke_m)
    theta = phi * (mg.g_residual_m + stroke - pts.x_m) / (MU_0 * mg.a_gap_m2)
    for curve, l_m, a_m2 in ((mg.core, mg.l_core_m, mg.a_core_m2),
                             (mg.casing, mg.l_casing_m, mg.a_casing_m2),
                             (mg.plunger, mg.l_plunger_m, mg.a_plunger_m2)):
        theta = theta + l_m * curve.h_of_b(phi / a_m2)
    return theta / n


#: Starts of the static fit (residual gap, turns as factors on the start values): the
#: turns are fixed only through the iron's saturation, and the fit has local minima in them.
STATIC_STARTS = ((1.0, 1.0), (0.3, 1.0), (3.0, 1.0), (1.0, 0.5), (1.0, 2.0), (1.0, 4.0))


def fit_static_magnetics(space: ModelSpace, pts: PsiPoints, sigma_i_A: float,
                         names: Sequence[str] = PSI_PARAMETERS) -> tuple[dict, float]:
    """Least squares of the static current at the psi-i points; (values, RMS / sigma_i)."""
    names = [n for n in names if n in space.specs]
    if not names:
        return dict(space.values), math.inf
    lo, hi = space.bounds(names)
    best = None
    for start_gap, start_n in STATIC_STARTS:
        vals0 = dict(space.values)
        for name, f in (("magnetic.g_residual_m", start_gap), ("coil.n_turns", start_n)):
            spec = space.specs[name]
            vals0[name] = float(np.clip(vals0[name] * f, spec.lo, spec.hi))
        z0 = np.clip(space.z_of(names, vals0), lo + 1e-6, hi - 1e-6)

        def res(z: np.ndarray, vals0: dict = vals0) -> np.ndarray:
            v = space.values_from_z(names, z) | {k: vals0[k] for k in vals0 if k not in names}
            return (static_current(space, v, pts) - pts.i_A) / sigma_i_A

        try:
            sol = least_squares(res, z0, bounds=(lo, hi), x_scale=1.0, max_nfev=80)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
            best_vals = space.values_from_z(names, sol.x)
    if best is None:
        return dict(space.values), math.inf
    return best_vals, float(math.sqrt(2 * best.cost / max(pts.i_A.size, 1)))


#: Magnetic descriptions tried, simplest first: the paper's three materials (arctan
#: law), one iron path (arctan), one iron path with a knee-shape parameter.
MAGNETIC_VARIANTS = ("paper", "single", "single-knee")
#: A later (richer) variant must cut the held-out static error by this fraction.
VARIANT_GAIN = 0.10


def apply_variant(space: ModelSpace, variant: str) -> None:
    """Switch ``space`` to a magnetic description of :data:`MAGNETIC_VARIANTS`."""
    if variant != "paper":
        space.use_single_iron(knee=variant == "single-knee")


def choose_magnetics(space: ModelSpace, setups, masks, val_setups, val_masks, sigma_i_A: float,
                     sigma_x_m: float) -> list[str]:
    """Fit each magnetic description to the training psi-i points, keep the one with the
    lowest error on the held-out events' points (a richer one only when it cuts that
    error by :data:`VARIANT_GAIN`); sets ``space`` to it. Returns notes."""
    t_ref = space.base.coil.t_ref_C
    stroke = space.values["mechanics.stroke_m"]
    r20 = space.values["coil.r20_ohm"]
    pts = psi_points(setups, masks, r20, t_ref, stroke, sigma_x_m)
    val_pts = psi_points(val_setups, val_masks, r20, t_ref, stroke, sigma_x_m)
    if pts is None or val_pts is None:
        return []
    if space.preset != "injector" or not {"magnetic.a_gap_m2", "coil.n_turns"} <= set(space.free):
        variants = ("paper",)
    else:
        variants = MAGNETIC_VARIANTS
    rows = []
    descriptions = {}
    for variant in variants:
        sp = space.copy()
        apply_variant(sp, variant)
        names = [n for n in PSI_PARAMETERS + ("magnetic.a_core_m2", KNEE) if n in sp.free]
        before = static_current(sp, sp.values, pts)
        rms0 = float(np.sqrt(np.mean((before - pts.i_A) ** 2)) / sigma_i_A)
        vals, rms1 = fit_static_magnetics(sp, pts, sigma_i_A, names)
        if not rms1 < rms0:
            vals, rms1 = dict(sp.values), rms0
        err = static_current(sp, vals, val_pts) - val_pts.i_A
        rows.append((variant, names, vals, rms1, float(np.sqrt(np.mean(err ** 2)) / sigma_i_A)))
        sp.values.update({n: vals[n] for n in names})
        descriptions[variant] = sp.magnetics()
    chosen = rows[0]
    for row in rows[1:]:
        if row[4] < (1 - VARIANT_GAIN) * chosen[4]:
            chosen = row
    variant, names, vals, _, _ = chosen
    apply_variant(space, variant)
    for n in names:
        space.values[n] = vals[n]
    # the static points are a few hundred samples at two stops: the dynamic fit has the
    # last word on the description (measured: SSE/n 1.38 with the one chosen here, 1.04
    # with another, on an injector of the benchmark)
    space.magnetic_descriptions = descriptions
    table = "; ".join(f"{v}: {tr:.3g} (train) / {va:.3g} (held out)" for v, _, _, tr, va in rows)
    return [f"magnetic description from {pts.i_A.size} psi-i points at the two stops, static "
            f"current error in noise levels: {table}; chosen: {variant} ("
            + ", ".join(f"{n.split('.')[-1]} {vals[n]:.4g}" for n in names) + ")"]


# --------------------------------------------------------------------------- 4. forces


def release_forces(setups: Sequence[EventSetup], masks: Sequence[np.ndarray], values: dict,
                   space: ModelSpace, stroke_m: float, sigma_x_m: float,
                   t_ref_C: float) -> tuple[list, list]:
    """(seat releases, pole releases) as (gas pressure [bar], magnetic force [N]) pairs."""
    n = values["coil.n_turns"]
    a_gap = values["magnetic.a_gap_m2"]
    r20 = values["coil.r20_ohm"]
    seat, pole = [], []
    tol = 3 * sigma_x_m + 0.02 * stroke_m
    for s, m in zip(setups, masks, strict=False):
        if not s.has_lift:
            continue
        r = r20 * (COPPER_T0_C + s.op.coil_temp_C) / (COPPER_T0_C + t_ref_C)
        psi = flux_linkage(s, r)
        x = np.nan_to_num(np.where(s.lift_mask & m, s.lift_m, np.nan), nan=np.nan)
        up = np.nonzero(x > tol)[0]
        if up.size:
            k = max(int(up[0]) - 1, 0)
            seat.append((s.op.p_gas_bar, (psi[k] / n) ** 2 / (2 * MU_0 * a_gap)))
        after = np.nonzero((s.t_s >= s.t_off_s) & (x < stroke_m - tol))[0]
        if s.switch_off and after.size and s.pattern.brake_close is None:
            k = max(int(after[0]) - 1, 0)
            if x[k] > stroke_m - tol:
                pole.append((s.op.p_gas_bar, (psi[k] / n) ** 2 / (2 * MU_0 * a_gap)))
    return seat, pole


def mechanics_from_releases(seat: list, pole: list, stroke_m: float, k_gas_prior: float,
                            fit_gas: bool = True) -> dict[str, float]:
    """Preload, gas-force factor (when ``fit_gas``) and spring rate from the release forces
    (see the module docstring)."""
    out: dict[str, float] = {}
    if len(seat) >= 3:
        p, f = np.array(seat).T
        k_gas = k_gas_prior
        if fit_gas and np.ptp(p) > 1.0:
            k_gas, pre = np.polyfit(p, f, 1)
            if not k_gas > 0:
                k_gas = k_gas_prior
        pre = float(np.median(f - k_gas * p))
        if pre > 0:
            out["mechanics.f_preload_N"] = pre
            out["mechanics.k_gas_N_per_bar"] = float(k_gas)
        if len(pole) >= 2 and pre > 0:
            pp, fp = np.array(pole).T
            k = float(np.median(fp - pre - k_gas * pp)) / stroke_m
            if k > 0:
                out["mechanics.k_spring_N_per_m"] = k
    return out


# --------------------------------------------------------------------------- apply


def _box(space: ModelSpace, name: str, value: float, lo: float, hi: float, source: str) -> None:
    spec = space.specs[name]
    lo, hi = min(lo, value), max(hi, value)
    space.specs[name] = dataclasses.replace(spec, prior=value if spec.log else spec.prior,
                                            lo=lo, hi=hi, source=source)
    space.values[name] = float(value)


def widen_boxes(space: ModelSpace) -> None:
    """Replace the boxes around the default injector by :data:`WIDE_BOXES` (log parameters)."""
    for name, (lo, hi) in WIDE_BOXES.items():
        spec = space.specs.get(name)
        if spec is None or not spec.log or spec.prior <= 0:
            continue
        space.specs[name] = dataclasses.replace(spec, lo=min(lo, spec.prior),
                                                hi=max(hi, spec.prior))


def _kept_if_better(space: ModelSpace, setups: Sequence[EventSetup], masks: Sequence[np.ndarray],
                    sigma_i_A: float, sigma_x_m: float, step) -> list[str]:
    """Apply ``step`` (a start-value heuristic that changes a copy of ``space`` and returns
    notes) only where it fits the training events better than the values before it.

    The static psi-i fit takes all the flux for gap flux: with leakage, hysteresis or a
    series resistance that the start's resistance does not know, it moves the magnetic
    circuit away from a start that was already close, and the dynamic fit cannot return.
    """
    trial = space.copy()
    notes = step(trial)
    if not notes:
        return []
    weights = Weights(sigma_i_A, sigma_x_m)
    old = Objective(space, setups, weights, True, masks).at()
    new = Objective(trial, setups, weights, True, masks).at()
    kept = new.sse < old.sse
    # the loser stays a start of the base fit: which of two unfitted starts fits better
    # was measured to say little about where the fit from each ends (SSE/n 72 against 1.0)
    loser = (dict(space.values) if kept else dict(trial.values))
    if trial.iron == space.iron and set(trial.specs) == set(space.specs):
        what = "the values before the static psi-i fit" if kept else "the static psi-i fit"
        space.alternative_starts[what] = loser
    # kept or not, every description the step fitted stays a candidate of the base fit
    space.magnetic_descriptions = trial.magnetic_descriptions
    if not kept:
        return [notes[0] + "; not kept: the start values before it fit the training events "
                           "better (kept as a further start of the base fit)"]
    alternatives = space.alternative_starts
    space.__dict__.update(trial.__dict__)
    space.alternative_starts = alternatives
    return notes


def initialise(space: ModelSpace, setups: Sequence[EventSetup], masks: Sequence[np.ndarray],
               sigma_i_A: float, sigma_x_m: float,
               val_setups: Sequence[EventSetup] | None = None,
               val_masks: Sequence[np.ndarray] | None = None) -> list[str]:
    """Start values and boxes from the training data (see the module docstring); notes.

    The held-out events (``val_setups``, default: the training ones) choose the
    magnetic description (:func:`choose_magnetics`).
    """
    notes: list[str] = []
    t_ref = space.base.coil.t_ref_C
    widen_boxes(space)
    free = set(space.free)
    r20 = r20_from_data(setups, masks, t_ref)
    if r20 is not None and "coil.r20_ohm" in free:
        f_lo, f_hi = MEASURED_BOX["coil.r20_ohm"]
        _box(space, "coil.r20_ohm", r20, r20 * f_lo, r20 * f_hi, "data: settled u/i")
        notes.append(f"coil resistance from the settled u/i or the flux balance: {r20:.4g} ohm "
                     f"at {t_ref:g} degC")
    stroke = stroke_from_lift(setups, masks)
    spec = space.specs["mechanics.stroke_m"]
    if stroke is not None and "mechanics.stroke_m" in free:
        f_lo, f_hi = MEASURED_BOX["mechanics.stroke_m"]
        _box(space, "mechanics.stroke_m", stroke, stroke * f_lo, min(stroke * f_hi, 0.0199),
             "data: lift plateau")
        notes.append(f"stroke from the lift plateau: {stroke * 1e3:.4g} mm")
    elif "mechanics.stroke_m" in free:
        f_lo, f_hi = STROKE_BOX_NO_LIFT
        space.specs["mechanics.stroke_m"] = dataclasses.replace(
            spec, lo=spec.prior * f_lo, hi=min(spec.prior * f_hi, 0.0199))
    stroke = space.values["mechanics.stroke_m"]
    notes += _kept_if_better(space, setups, masks, sigma_i_A, sigma_x_m, lambda sp: choose_magnetics(
        sp, setups, masks, val_setups or setups, val_masks or masks, sigma_i_A, sigma_x_m))
    seat, pole = release_forces(setups, masks, space.values, space, stroke, sigma_x_m, t_ref)
    mech = mechanics_from_releases(seat, pole, stroke, space.values["mechanics.k_gas_N_per_bar"],
                                   "mechanics.k_gas_N_per_bar" in free)
    mech = {n: v for n, v in mech.items()
            if n in free and space.specs[n].lo <= v <= space.specs[n].hi}
    if mech:
        # a heuristic (the force a sample after the release): kept only where it fits better
        obj = Objective(space, setups, Weights(sigma_i_A, sigma_x_m), True, masks)
        old, new = obj.residuals([space.values, space.values | mech])
        if new.sse < old.sse:
            space.values.update(mech)
            notes.append("mechanics from the forces at the release instants: "
                         + ", ".join(f"{n.split('.')[-1]} {v:.4g}" for n, v in mech.items()))
    return notes
