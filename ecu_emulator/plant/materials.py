"""Nonlinear B-H curves of the magnetic materials (paper Eq. 1).

The paper measured H(B) for each material and stored it as an inverse
look-up table. We do the same: a curve is given as a monotonic table of
(H [A/m], B [T]) points and resampled once onto a *uniform* B grid, so that
the integrator can look up H(B) with one multiplication and one linear
interpolation (no search) in its inner loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MU_0 = 4e-7 * np.pi  # vacuum permeability [H/m]

#: Points of every resampled inverse table (uniform in B from 0 to b_max_T).
INVERSE_TABLE_POINTS = 1024


@dataclass(frozen=True)
class BHCurve:
    """A measured (or datasheet) magnetisation curve of one material.

    ``h_A_per_m`` and ``b_T`` are the table, starting at the origin, both
    strictly increasing (the anhysteretic curve, Eq. 1). Beyond the last point
    the material is taken as fully saturated: dB/dH = mu_0.
    """

    name: str
    h_A_per_m: tuple[float, ...]
    b_T: tuple[float, ...]
    source: str = ""
    b_max_T: float = 3.0  # extent of the resampled inverse table [T]
    _inverse: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h = np.asarray(self.h_A_per_m, dtype=float)
        b = np.asarray(self.b_T, dtype=float)
        if h.ndim != 1 or h.shape != b.shape or h.size < 3:
            raise ValueError(f"BHCurve {self.name!r}: h_A_per_m and b_T must be 1-D tables "
                             f"of equal length >= 3 (got {h.shape} and {b.shape})")
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(b))):
            raise ValueError(f"BHCurve {self.name!r}: table values must be finite")
        if h[0] != 0.0 or b[0] != 0.0:
            raise ValueError(f"BHCurve {self.name!r}: table must start at H=0, B=0")
        if np.any(np.diff(h) <= 0) or np.any(np.diff(b) <= 0):
            raise ValueError(f"BHCurve {self.name!r}: h_A_per_m and b_T must be strictly "
                             "increasing (a B-H curve is monotonic)")
        # The slope may not fall below mu_0 anywhere: a material is never
        # less permeable than vacuum, and the inverse table relies on it.
        if np.any(np.diff(b) / np.diff(h) < MU_0 * (1 - 1e-9)):
            raise ValueError(f"BHCurve {self.name!r}: dB/dH must be >= mu_0 in every segment")
        if not self.b_max_T > b[-1]:
            raise ValueError(f"BHCurve {self.name!r}: b_max_T must exceed the last table B "
                             f"({b[-1]} T)")
        b_grid = np.linspace(0.0, self.b_max_T, INVERSE_TABLE_POINTS)
        h_grid = np.interp(b_grid, b, h)
        beyond = b_grid > b[-1]
        h_grid[beyond] = h[-1] + (b_grid[beyond] - b[-1]) / MU_0
        object.__setattr__(self, "_inverse", h_grid)

    @property
    def inverse_table(self) -> np.ndarray:
        """H [A/m] at ``INVERSE_TABLE_POINTS`` uniform B points from 0 to ``b_max_T``."""
        return self._inverse

    def h_of_b(self, b_T: np.ndarray | float) -> np.ndarray:
        """Field strength H [A/m] for flux density B [T] (odd in B)."""
        b = np.asarray(b_T, dtype=float)
        grid = np.linspace(0.0, self.b_max_T, INVERSE_TABLE_POINTS)
        mag = np.abs(b)
        h = np.interp(mag, grid, self._inverse)
        over = mag > self.b_max_T
        h = np.where(over, self._inverse[-1] + (mag - self.b_max_T) / MU_0, h)
        return np.sign(b) * h

    def energy_density(self, b_T: float) -> float:
        """Stored magnetic energy density, the integral of H dB from 0 to |B| [J/m^3]."""
        mag = abs(float(b_T))
        n = 2001
        bb = np.linspace(0.0, mag, n)
        return float(np.trapezoid(self.h_of_b(bb), bb))

    def mu_r_initial(self) -> float:
        """Relative permeability of the first table segment (unsaturated)."""
        return float(self.b_T[1] / self.h_A_per_m[1] / MU_0)


def saturating_curve(name: str, mu_r_initial: float, j_sat_T: float, source: str,
                     h_max_A_per_m: float = 4e5, points: int = 80) -> BHCurve:
    """A smooth soft-magnetic curve B(H) = mu_0 H + J_s (2/pi) atan(pi (mu_r-1) mu_0 H / (2 J_s)).

    The arctan form has the given initial relative permeability and saturates
    to the polarisation ``j_sat_T`` [T]; it is sampled on a geometric H grid so
    the knee is resolved. Used for the default materials when no measured
    table is at hand (stated as an assumption where used).
    """
    if mu_r_initial <= 1:
        raise ValueError(f"mu_r_initial must be > 1 (got {mu_r_initial})")
    if j_sat_T <= 0:
        raise ValueError(f"j_sat_T must be > 0 T (got {j_sat_T})")
    h = np.concatenate([[0.0], np.geomspace(1.0, h_max_A_per_m, points - 1)])
    b = MU_0 * h + j_sat_T * (2 / np.pi) * np.arctan(
        np.pi * (mu_r_initial - 1) * MU_0 * h / (2 * j_sat_T))
    return BHCurve(name=name, h_A_per_m=tuple(h), b_T=tuple(b), source=source)
