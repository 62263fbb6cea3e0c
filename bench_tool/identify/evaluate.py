"""Run the model for many parameter sets over many measured events, in few batch calls.

``simulate_batch`` shares one set of B-H curves and one effect tuple per call;
the parameter sets of a finite-difference Jacobian differ mostly in other
parameters, so they are grouped by (B-H, effects, sample rate) and each group
is one parallel call. The prediction is sampled at the measured times.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Iterator, Mapping, Sequence

import numpy as np

from ecu_emulator.plant import Trace, simulate_batch, simulate_batch_driven

from .events import EventSetup
from .model import ModelSpace


@dataclass(frozen=True)
class Prediction:
    """The model at one event: current and lift at the measured times, and the full trace."""

    i_A: np.ndarray
    lift_m: np.ndarray
    trace: Trace


class Watchdog:
    """Ends the process with one clear message if one batch simulation runs longer than
    ``limit_s``: the compiled plant cannot be interrupted, and a plant bug can make a
    simulation loop forever (one did: a needle released and pushed back within one
    integrator step, fixed in ``ecu_emulator.plant._kernel``). For command-line use
    only; batches run inside ``with Watchdog():`` in this thread are watched."""

    def __init__(self, limit_s: float = 120.0, exit_code: int = 1):
        self.limit_s = limit_s
        self.exit_code = exit_code
        self._started: float | None = None     # monotonic start of the running batch
        self._what = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._token: contextvars.Token | None = None

    @contextlib.contextmanager
    def batch(self, what: str) -> Iterator[None]:
        """Watch one batch simulation (``what`` names it in the message)."""
        self._what, self._started = what, time.monotonic()
        try:
            yield
        finally:
            self._started = None

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            t0 = self._started
            if t0 is not None and time.monotonic() - t0 > self.limit_s:
                sys.stderr.write(f"error: a plant simulation did not return within "
                                 f"{self.limit_s:.0f} s ({self._what}); this is a plant bug "
                                 "(an endless impact loop at a stop), not bad input\n")
                sys.stderr.flush()
                os._exit(self.exit_code)

    def __enter__(self) -> "Watchdog":
        self._token = _ACTIVE_WATCHDOG.set(self)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._token is not None:
            _ACTIVE_WATCHDOG.reset(self._token)


#: The watchdog of the enclosing ``with Watchdog():`` (None outside one).
_ACTIVE_WATCHDOG: contextvars.ContextVar[Watchdog | None] = contextvars.ContextVar(
    "active_watchdog", default=None)


def _watched(what: str) -> contextlib.AbstractContextManager:
    watchdog = _ACTIVE_WATCHDOG.get()
    return watchdog.batch(what) if watchdog is not None else contextlib.nullcontext()


def sample_trace(trace: Trace, setup: EventSetup, column: np.ndarray) -> np.ndarray:
    """A trace column at the measured sample times (0 before switch-on)."""
    if setup.index is not None:
        idx = np.minimum(setup.index, column.size - 1)
        return column[idx]
    out = np.interp(setup.t_s, trace.t_s, column)
    out[setup.t_s < 0] = 0.0
    return out


def predict_many(space: ModelSpace, value_sets: Sequence[Mapping[str, float]],
                 setups: Sequence[EventSetup]) -> list[list[Prediction]]:
    """Predictions ``[k][e]`` for value set k at event e."""
    jobs: dict[tuple, list[tuple[int, int]]] = {}
    built: list = []
    for k, vals in enumerate(value_sets):
        params = space.build_params(vals)
        effects = space.build_effects(vals)
        built.append((params, effects))
        for e, s in enumerate(setups):
            # the effects themselves (frozen): strength and shape settings alike
            key = (space.bh_key(vals), effects, s.sim_rate_hz)
            jobs.setdefault(key, []).append((k, e))
    out: list[list[Prediction | None]] = [[None] * len(setups) for _ in value_sets]
    for key, members in jobs.items():
        plist, ops, pats, sense = [], [], [], []
        for k, e in members:
            params, _ = built[k]
            s = setups[e]
            if params.power_stage.sense_stage != s.sense_stage:
                params = params.with_changes(**{"power_stage.sense_stage": s.sense_stage})
            stage = s.off_stage if space.drive == "sense-stage" else None
            if stage is not None:
                params = params.with_changes(**stage.as_changes(params.power_stage.u_clamp_V))
            sense.append(s.off_intervals if stage is not None else None)
            plist.append(params)
            ops.append(s.op)
            pats.append(s.pattern)
        effects = built[members[0][0]][1]
        with _watched(f"{len(plist)} events, effects {[e.name for e in effects] or 'none'}"):
            if space.voltage_driven:
                volts = [setups[e].drive_voltage for _, e in members]
                traces = simulate_batch_driven(plist, ops, pats, volts, effects=effects,
                                               sample_rate_hz=key[2], sense_intervals=sense)
            else:
                traces = simulate_batch(plist, ops, pats, effects=effects, sample_rate_hz=key[2])
        for (k, e), tr in zip(members, traces, strict=False):
            s = setups[e]
            out[k][e] = Prediction(sample_trace(tr, s, tr.i_coil_A),
                                   sample_trace(tr, s, tr.lift_m), tr)
    return out  # type: ignore[return-value]


def predict(space: ModelSpace, values: Mapping[str, float] | None,
            setups: Sequence[EventSetup]) -> list[Prediction]:
    """Predictions at every event for one set of values (default: the space's own)."""
    return predict_many(space, [space.values if values is None else values], setups)[0]
