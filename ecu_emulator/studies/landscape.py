"""The brake-pulse landscape (the paper's Fig. 9) as a study: one task per sweep row.

A sweep is the bouncing energy (Eq. 15) and the first-impact speed at one
stop over a (t_p, t_b) grid of one brake pulse (the other brake off), on
one injector at one operating point; invalid patterns (the brake past the
main pulse or the record) are NaN. :func:`sweep` runs the whole grid in one
``simulate_batch`` call in this process (the serial path);
:func:`sweep_study` runs one :func:`sweep_row` task per ``t_p`` value on the
study engine (:mod:`.engine`) and gives the same maps bit for bit (every
event of a batch is integrated on its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..plant import DrivePattern, InjectorParameters, OperatingPoint, simulate_batch
from .engine import EngineConfig, StudyResult, run_study

__all__ = ["RowTask", "sweep", "sweep_row", "sweep_study"]


def _pattern(base: DrivePattern, stop: str, t_p: float, t_b: float) -> DrivePattern:
    if stop == "pole":
        return base.with_brakes(t_p, t_b, None, None)
    return base.with_brakes(None, None, t_p, t_b)


def _valid(base: DrivePattern, stop: str, t_p: float, t_b: float) -> bool:
    if stop == "pole":
        return t_p + t_b < base.t_inj_s
    return t_p + t_b < base.t_record_after_off_s


def sweep(params: InjectorParameters, op: OperatingPoint, base: DrivePattern, stop: str,
          tp_values: Sequence[float], tb_values: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Energy and first-impact speed [m/s] over the (t_p, t_b) grid [s] of
    ``stop`` ("pole": opening brake, "seat": closing brake), shape
    (len(tp_values), len(tb_values)); NaN where invalid."""
    if stop not in ("pole", "seat"):
        raise ValueError(f"stop must be 'pole' or 'seat' (got {stop!r})")
    grid = [(a, b) for a in tp_values for b in tb_values]
    valid = [g for g in grid if _valid(base, stop, *g)]
    traces = simulate_batch(params, [op] * len(valid), [_pattern(base, stop, *g) for g in valid])
    w = np.full((len(tp_values), len(tb_values)), np.nan)
    v = np.full_like(w, np.nan)
    index = {g: tr for g, tr in zip(valid, traces)}
    for i, a in enumerate(tp_values):
        for j, b in enumerate(tb_values):
            tr = index.get((a, b))
            if tr is None:
                continue
            w[i, j] = tr.bouncing_energy(stop)
            im = tr.first_impact(stop)
            v[i, j] = abs(im.v_before_m_s) if im else np.nan
    return w, v


@dataclass(frozen=True)
class RowTask:
    """One row of a sweep: one ``t_p`` [s] and every ``t_b`` [s]."""

    params: InjectorParameters
    op: OperatingPoint
    base: DrivePattern
    stop: str
    t_p_s: float
    tb_values_s: tuple[float, ...]


def sweep_row(task: RowTask) -> tuple[np.ndarray, np.ndarray]:
    """Energies and impact speeds of one row (1-D arrays over ``t_b``)."""
    w, v = sweep(task.params, task.op, task.base, task.stop, [task.t_p_s], task.tb_values_s)
    return w[0], v[0]


def sweep_study(params: InjectorParameters, op: OperatingPoint, base: DrivePattern, stop: str,
                tp_values: Sequence[float], tb_values: Sequence[float],
                engine: EngineConfig = EngineConfig(), client=None
                ) -> tuple[np.ndarray, np.ndarray, StudyResult]:
    """:func:`sweep` with one task per row on the study engine; returns the
    maps (rows of failed tasks NaN, none expected) and the study result."""
    tasks = [RowTask(params, op, base, stop, float(a), tuple(float(b) for b in tb_values))
             for a in tp_values]
    res = run_study(sweep_row, tasks, engine, name=f"landscape-{stop}", client=client)
    w = np.full((len(tp_values), len(tb_values)), np.nan)
    v = np.full_like(w, np.nan)
    for o in res.outcomes:
        if o.ok:
            w[o.index], v[o.index] = o.value
    return w, v, res
