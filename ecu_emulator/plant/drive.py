"""Drive patterns: the main injection pulse and its two brake pulses (section 4.2).

Time 0 is the switch-on edge of the main pulse. The supply is connected from
0 to ``t_inj_s`` (the injection duration). The opening brake switches the
supply *off* for ``t_b_o`` starting at ``t_p_o`` (measured from switch-on);
the closing brake switches it *on* again for ``t_b_c`` starting at ``t_p_c``
(measured from switch-off, the pulse end). Off means the power stage's off
state: the paper's sense stage (state 2) or, without it, clamp/freewheel
(state 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class DriveState(IntEnum):
    """Power-stage state, as in the measurement format's ``drive`` column."""

    OFF = 0        #: clamp until the current is zero, then open circuit
    SUPPLY = 1     #: supply connected to the coil
    SENSE = 2      #: the paper's low-current sense stage (section 3.1)


@dataclass(frozen=True)
class BrakePulse:
    """One brake pulse: position ``t_p_s`` and width ``t_b_s`` [s] (Eqs. 17-18)."""

    t_p_s: float
    t_b_s: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.t_p_s) and np.isfinite(self.t_b_s)):
            raise ValueError("brake pulse times must be finite")
        if self.t_p_s < 0:
            raise ValueError(f"brake pulse t_p_s = {self.t_p_s!r} must be >= 0 s")
        if self.t_b_s < 0:
            raise ValueError(f"brake pulse t_b_s = {self.t_b_s!r} must be >= 0 s")


@dataclass(frozen=True)
class DrivePattern:
    """Main pulse plus optional opening and closing brake pulses.

    ``t_record_after_off_s`` is how long the event is recorded after the
    pulse end (the closing and its bounces). The record ends at
    ``t_inj_s + t_record_after_off_s``.
    """

    t_inj_s: float = 4.5e-3
    brake_open: BrakePulse | None = None
    brake_close: BrakePulse | None = None
    t_record_after_off_s: float = 3.5e-3

    def __post_init__(self) -> None:
        if not (0 < self.t_inj_s <= 0.1):
            raise ValueError(f"t_inj_s = {self.t_inj_s!r} is outside the allowed range (0, 0.1] s")
        if not (0 < self.t_record_after_off_s <= 0.1):
            raise ValueError(f"t_record_after_off_s = {self.t_record_after_off_s!r} is outside "
                             "the allowed range (0, 0.1] s")
        bo, bc = self.brake_open, self.brake_close
        if bo is not None and bo.t_b_s > 0 and bo.t_p_s + bo.t_b_s >= self.t_inj_s:
            raise ValueError("opening brake pulse must end before the main pulse ends "
                             f"(t_p_o + t_b_o = {bo.t_p_s + bo.t_b_s!r} s >= t_inj = {self.t_inj_s!r} s)")
        if bc is not None and bc.t_b_s > 0 and bc.t_p_s + bc.t_b_s >= self.t_record_after_off_s:
            raise ValueError("closing brake pulse must end inside the record "
                             f"(t_p_c + t_b_c = {bc.t_p_s + bc.t_b_s!r} s)")

    @property
    def t_end_s(self) -> float:
        """End of the record [s]."""
        return self.t_inj_s + self.t_record_after_off_s

    def edges(self, sense_stage: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Switching edges: times [s] (increasing, first 0) and the state from each on."""
        off = int(DriveState.SENSE if sense_stage else DriveState.OFF)
        on = int(DriveState.SUPPLY)
        times = [0.0]
        states = [on]
        bo, bc = self.brake_open, self.brake_close
        if bo is not None and bo.t_b_s > 0:
            times += [bo.t_p_s, bo.t_p_s + bo.t_b_s]
            states += [off, on]
        times.append(self.t_inj_s)
        states.append(off)
        if bc is not None and bc.t_b_s > 0:
            times += [self.t_inj_s + bc.t_p_s, self.t_inj_s + bc.t_p_s + bc.t_b_s]
            states += [on, off]
        # A brake at position 0 coincides with an edge; keep the later state
        # only (plain floats: called twice per event, numpy's per-call cost
        # on a handful of values is most of the time).
        last = len(times) - 1
        keep = [k for k in range(last + 1) if k == last or times[k + 1] > times[k]]
        return (np.array([times[k] for k in keep], dtype=float),
                np.array([states[k] for k in keep], dtype=np.int64))

    def with_brakes(self, t_p_o: float | None = None, t_b_o: float | None = None,
                    t_p_c: float | None = None, t_b_c: float | None = None) -> "DrivePattern":
        """A copy with new brake pulses [s]; a ``None`` pair leaves that brake out."""
        bo = BrakePulse(t_p_o, t_b_o) if t_p_o is not None and t_b_o is not None else None
        bc = BrakePulse(t_p_c, t_b_c) if t_p_c is not None and t_b_c is not None else None
        return DrivePattern(self.t_inj_s, bo, bc, self.t_record_after_off_s)
