"""Change detection on a held pattern's measured energy (CUSUM).

A converged strategy holds one pattern. Its energy then only changes when
the plant or the operating point moves under it; probing again without
such a change costs energy and gains nothing. :class:`LevelMonitor` is a
one-sided CUSUM (Page's test) on ``log W`` against the held level:

* the first ``n_learn`` (6) measurements give the level ``mu0`` (median) and
  the noise ``sigma`` (1.4826 x median absolute deviation, at least
  ``sigma_floor``), both in log units;
* afterwards each measurement adds ``min((log W - mu0) / sigma - k, clip)``
  to ``S = max(0, S + ...)``; an alarm is raised when ``S > h``.

The clip makes one spike (a misfire, a ripple peak) unable to raise the
alarm alone: with the defaults (k = 0.5, h = 5, clip = 2.5) a rise of 4
sigma or more (1.5x at the 10 % noise floor) alarms on its third cycle, a
sustained 1-sigma rise within about ten. Log units because the energy's
noise and its changes are multiplicative (cliffs of x10-x1000, ripple of a
few per cent of the level).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LevelMonitor", "MonitorConfig"]


@dataclass(frozen=True)
class MonitorConfig:
    """Tuning of :class:`LevelMonitor` (log units; see the module docstring).

    ``sigma_floor`` 0.1: the measured energy's cycle-to-cycle scatter near
    the optimum is ~10-30 % (rail ripple, ADC noise), so a smaller estimate
    from four samples would be luck.
    """

    n_learn: int = 6
    k: float = 0.5
    h: float = 5.0
    clip: float = 2.5
    sigma_floor: float = 0.1

    def __post_init__(self) -> None:
        if self.n_learn < 2:
            raise ValueError("MonitorConfig.n_learn must be >= 2")
        if not (self.h > 0 and self.clip > 0 and self.sigma_floor > 0 and self.k >= 0):
            raise ValueError("MonitorConfig needs h, clip, sigma_floor > 0 and k >= 0")


class LevelMonitor:
    """One-sided CUSUM on ``log W`` against the held level.

    ``update(W)`` returns True on the measurement that raises the alarm
    (then the monitor restarts learning). Non-positive or non-finite W are
    ignored.
    """

    def __init__(self, config: MonitorConfig | None = None) -> None:
        self.config = config or MonitorConfig()
        self.n_alarms = 0
        self.reset()

    def reset(self) -> None:
        """Forget the level; the next ``n_learn`` measurements learn it."""
        self._learn: list[float] = []
        self.mu0 = math.nan
        self.sigma = math.nan
        self.S = 0.0

    @property
    def learning(self) -> bool:
        """True while the level is not known yet."""
        return not math.isfinite(self.mu0)

    def level(self) -> float:
        """The held level [W] (NaN while learning)."""
        return math.exp(self.mu0) if math.isfinite(self.mu0) else math.nan

    def noise_W(self) -> float:
        """Standard deviation of one measurement around the level [W]
        (linearised from log units; NaN while learning)."""
        return self.level() * self.sigma if math.isfinite(self.mu0) else math.nan

    def update(self, W: float) -> bool:
        """Add one measurement [W]; True when a rise of the level is detected."""
        if not (math.isfinite(W) and W > 0):
            return False
        x = math.log(W)
        cfg = self.config
        if self.learning:
            self._learn.append(x)
            if len(self._learn) >= cfg.n_learn:
                arr = np.asarray(self._learn)
                self.mu0 = float(np.median(arr))
                self.sigma = max(cfg.sigma_floor,
                                 1.4826 * float(np.median(np.abs(arr - self.mu0))))
            return False
        s = (x - self.mu0) / self.sigma - cfg.k
        self.S = max(0.0, self.S + min(s, cfg.clip))
        if self.S > cfg.h:
            self.n_alarms += 1
            self.reset()
            return True
        return False
