"""The injector family: random injectors that open and close, and their events.

Ranges (uniform unless marked log-uniform):

======================  ======================  ======================  ======================
stroke                  0.1-0.5 mm              turns                   100-500
moving mass             2-8 g                   spring (log)            2-20 kN/m
preload                 2-10 N                  R20                     2-8 ohm
clamp                   30-60 V                 k_gas                   0.3-1.0 N/bar
damping (log)           0.3-3 N s/m             restitution seat/pole   0.3-0.7
residual gap            20-80 um                parasitic gap           5-40 um
iron path               20-60 mm                iron/pole area          1.0-1.6
steel mu_r (log)        400-4000                steel B_sat             1.3-2.1 T
switch resistance       0.05-0.3 ohm            off-state R (log)       300-3000 ohm
sense stage             2-12 V through 20-300 ohm (when the stage is fitted)
======================  ======================  ======================  ======================

**Pole area from pull-in, then reject and redraw.** Turns and resistance are
drawn independently, so a fixed pole area would give many injectors that never
open (or saturate before they pull). The pole area is therefore chosen from the
pull-in condition: the gap-dominated steady force ``mu0 A (N i)^2 / (2 g0^2)``
at full gap ``g0`` and the weakest current (11 V, 90 degC) must exceed preload +
gas force at 10 bar by a drawn factor of 2-5, and the saturated force ``B_sat^2
A / (2 mu0)`` must exceed the force at the pole twice over. A draw is rejected
(and the next one taken from the same generator) when that area is outside
5-200 mm^2, when the worst corner (11 V, 90 degC, 10 bar) does not reach the
pole within 3 ms, or when the best holding corner (14 V, 20 degC, 5 bar, sense
stage on if fitted) does not reach the seat within 3 ms after switch-off.
:attr:`Draw.n_rejected` counts the rejections.

Events (:func:`draw_events`): supply 11-14 V, coil temperature 20-90 degC, gas
5-10 bar, main pulse = the injector's own opening time at that point + 1-2.5
ms; every second event has brake pulses placed relative to the opening and
closing times; the edges fall on the 100 kHz sample grid (``grid_hz``); every
event is checked to open and close within its record
(the brakes are redrawn, then dropped, if not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .model import TruthTrace, simulate
from .parameters import (MU0, Coil, Effects, EventSpec, Magnetics, Mechanics, PowerStage, Steel,
                         TruthInjector)

U_RANGE_V = (11.0, 14.0)
TEMP_RANGE_C = (20.0, 90.0)
P_RANGE_BAR = (5.0, 10.0)
T_AFTER_S = 4.0e-3
_OPEN_LIMIT_S = 3.0e-3
_CLOSE_LIMIT_S = 3.0e-3
_AREA_RANGE_M2 = (5e-6, 200e-6)
_MAX_DRAWS = 200


@dataclass(frozen=True)
class Draw:
    """A drawn injector, its nominal opening/closing times and the rejections before it."""

    injector: TruthInjector
    n_rejected: int
    t_open_worst_s: float
    t_close_best_s: float


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _log_u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _candidate(rng: np.random.Generator, sense_stage: bool, effects: Effects, seed) -> TruthInjector | None:
    mech = Mechanics(
        stroke_m=_u(rng, 0.1e-3, 0.5e-3), mass_kg=_u(rng, 2e-3, 8e-3),
        k_spring_N_per_m=_log_u(rng, 2e3, 20e3), preload_N=_u(rng, 2.0, 10.0),
        k_gas_N_per_bar=_u(rng, 0.3, 1.0), damping_Ns_per_m=_log_u(rng, 0.3, 3.0),
        e_seat=_u(rng, 0.3, 0.7), e_pole=_u(rng, 0.3, 0.7))
    coil = Coil(r20_ohm=_u(rng, 2.0, 8.0))
    power = PowerStage(u_clamp_V=_u(rng, 30.0, 60.0), r_switch_ohm=_u(rng, 0.05, 0.3),
                       r_off_ohm=_log_u(rng, 300.0, 3000.0), sense_stage=sense_stage,
                       u_sense_V=_u(rng, 2.0, 12.0), r_sense_ohm=_u(rng, 20.0, 300.0))
    n_turns = float(rng.integers(100, 501))
    g_res = _u(rng, 20e-6, 80e-6)
    steel = Steel(mu_r_initial=_log_u(rng, 400.0, 4000.0), b_sat_T=_u(rng, 1.3, 2.1))
    pull_factor = _u(rng, 2.0, 5.0)
    iron_ratio = _u(rng, 1.0, 1.6)
    l_iron = _u(rng, 20e-3, 60e-3)
    g_par = _u(rng, 5e-6, 40e-6)
    # Pull-in sizing (see the module docstring).
    i_weak = U_RANGE_V[0] / (coil.resistance_ohm(TEMP_RANGE_C[1]) + power.r_switch_ohm)
    f_need = mech.preload_N + mech.k_gas_N_per_bar * P_RANGE_BAR[1]
    g0 = g_res + mech.stroke_m
    a_pull = pull_factor * 2.0 * f_need * g0 * g0 / (MU0 * (n_turns * i_weak) ** 2)
    f_pole = f_need + mech.k_spring_N_per_m * mech.stroke_m
    a_sat = 2.0 * 2.0 * MU0 * f_pole / steel.b_sat_T ** 2
    a_pole = max(a_pull, a_sat)
    if not _AREA_RANGE_M2[0] <= a_pole <= _AREA_RANGE_M2[1]:
        return None
    mag = Magnetics(n_turns=n_turns, a_pole_m2=a_pole, a_iron_m2=iron_ratio * a_pole, l_iron_m=l_iron,
                    g_residual_m=g_res, g_parasitic_m=g_par, steel=steel)
    return TruthInjector(magnetics=mag, mechanics=mech, coil=coil, power_stage=power, effects=effects, seed=seed)


def worst_corner(t_inj_s: float = 6e-3) -> EventSpec:
    """Weakest pull: lowest supply, hottest coil, highest gas pressure."""
    return EventSpec(t_inj_s=t_inj_s, t_after_s=T_AFTER_S, u_supply_V=U_RANGE_V[0], temp_C=TEMP_RANGE_C[1],
                     p_gas_bar=P_RANGE_BAR[1])


def best_hold_corner(t_inj_s: float = 6e-3) -> EventSpec:
    """Strongest hold: highest supply, coldest coil, lowest gas pressure."""
    return EventSpec(t_inj_s=t_inj_s, t_after_s=T_AFTER_S, u_supply_V=U_RANGE_V[1], temp_C=TEMP_RANGE_C[0],
                     p_gas_bar=P_RANGE_BAR[0])


def draw_injector(seed: int, sense_stage: bool | None = None, effects: Effects | None = None) -> Draw:
    """Draw an injector of the family that opens and closes at every operating corner.

    :param seed: seed of the generator (same seed, same injector).
    :param sense_stage: fit the sense stage; None draws it (probability 1/2).
    :param effects: optional physics; the check that it opens and closes is made
        with these effects on, so a strong adhesion or eddy current is part of
        the draw.
    """
    rng = np.random.default_rng(seed)
    if sense_stage is None:
        sense_stage = bool(rng.integers(0, 2))
    effects = effects or Effects()
    for n_rejected in range(_MAX_DRAWS):
        inj = _candidate(rng, sense_stage, effects, seed)
        if inj is None:
            continue
        weak = simulate(inj, worst_corner())
        if weak.t_open_s is None or weak.t_open_s > _OPEN_LIMIT_S:
            continue
        hold = simulate(inj, best_hold_corner())
        if hold.t_closed_s is None or hold.t_closed_s - hold.spec.t_inj_s > _CLOSE_LIMIT_S:
            continue
        return Draw(inj, n_rejected, weak.t_open_s, hold.t_closed_s - hold.spec.t_inj_s)
    raise RuntimeError(f"seed {seed}: no injector of the family opened and closed in {_MAX_DRAWS} draws")


def opens_and_closes(trace: TruthTrace) -> bool:
    """True when the needle reached the pole and came back to the seat in the record."""
    return trace.opened and trace.closed and trace.t_open_s < trace.spec.t_inj_s


def _brakes(rng: np.random.Generator, t_open: float, t_close: float, t_inj: float) -> dict:
    t_b_o = _u(rng, 0.05e-3, 0.2e-3)
    t_p_o = min(_u(rng, 0.6, 0.9) * t_open, t_inj - t_b_o - 0.2e-3)
    return {"t_p_open_s": max(t_p_o, 0.0), "t_b_open_s": t_b_o,
            "t_p_close_s": _u(rng, 0.2, 0.7) * t_close, "t_b_close_s": _u(rng, 0.03e-3, 0.1e-3)}


def _width_onto(start: float, target: float) -> float:
    """The float width w with ``start + w == target`` exactly (in floating point).

    An edge the simulator computes as a sum (brake start + width) otherwise lands one ulp
    before or after its sample, and the sample then shows the old state (the edge looks
    a whole sample later to a reader that puts it at the first sample in the new state:
    a 10 us error of a 70 V step in the flux integral).
    """
    w = target - start
    for _ in range(64):
        got = start + w
        if got == target:
            return w
        w = float(np.nextafter(w, np.inf if got < target else -np.inf))
    raise ArithmeticError(f"no width puts {start!r} + w on {target!r}")


def on_grid(spec: EventSpec, rate_hz: float | None) -> EventSpec:
    """Edge times rounded to the sample grid (widths to at least one sample), every edge
    of :meth:`EventSpec.edges` exactly equal to its sample time k / ``rate_hz`` (the
    samples of :func:`.model.simulate`), so that the sample at an edge shows the new
    state, as the bench's synchronous driver and recorder do."""
    if rate_hz is None:
        return spec

    def k(t: float, least: int = 0) -> int:
        return max(round(t * rate_hz), least)

    k_inj, k_po, k_pc = k(spec.t_inj_s, 1), k(spec.t_p_open_s), k(spec.t_p_close_s)
    k_bo = k(spec.t_b_open_s, int(spec.t_b_open_s > 0))
    k_bc = k(spec.t_b_close_s, int(spec.t_b_close_s > 0))
    t_inj, t_po = k_inj / rate_hz, k_po / rate_hz
    t_pc = _width_onto(t_inj, (k_inj + k_pc) / rate_hz) if k_pc else 0.0
    t_bo = _width_onto(t_po, (k_po + k_bo) / rate_hz) if k_bo else 0.0
    t_bc = _width_onto(t_inj + t_pc, (k_inj + k_pc + k_bc) / rate_hz) if k_bc else 0.0
    return replace(spec, t_inj_s=t_inj, t_after_s=k(spec.t_after_s, 1) / rate_hz, t_p_open_s=t_po,
                   t_b_open_s=t_bo, t_p_close_s=t_pc, t_b_close_s=t_bc)


def draw_events(inj: TruthInjector, n_events: int = 12, seed: int = 0,
                grid_hz: float | None = 100e3) -> list[EventSpec]:
    """Operating points and drive patterns of ``n_events`` events that all open and close.

    :param grid_hz: drive edges fall on this sample grid (the bench clocks the
        driver and the recorder alike); None leaves them anywhere.
    """
    rng = np.random.default_rng(seed)
    specs = []
    for k in range(n_events):
        point = {"u_supply_V": _u(rng, *U_RANGE_V), "temp_C": _u(rng, *TEMP_RANGE_C),
                 "p_gas_bar": _u(rng, *P_RANGE_BAR)}
        probe = simulate(inj, EventSpec(t_inj_s=6e-3, t_after_s=T_AFTER_S, **point))
        t_inj = probe.t_open_s + _u(rng, 1.0e-3, 2.5e-3)
        plain = on_grid(EventSpec(t_inj_s=t_inj, t_after_s=T_AFTER_S, **point), grid_hz)
        spec = plain
        if k % 2 == 1:
            t_close = probe.t_closed_s - 6e-3
            for _ in range(10):
                brakes = _brakes(rng, probe.t_open_s, t_close, plain.t_inj_s)
                candidate = on_grid(replace(plain, **brakes), grid_hz)
                if opens_and_closes(simulate(inj, candidate)):
                    spec = candidate
                    break
        specs.append(spec)
    return specs
