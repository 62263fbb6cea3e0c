"""Coil temperature observer of the paper's Eq. 14.

theta_coil = k_cu * u_batt,ss / i_c,ss: with the valve fully open and the
current settled, u/i is the coil resistance, and copper's resistance is
proportional to (234.5 + theta) [deg C]. So theta = k_cu * R - 234.5 with
k_cu = (234.5 + t_ref) / R(t_ref) [K/ohm]; the paper's k_cu absorbs the
offset into its temperature scale.
"""

from __future__ import annotations

from .parameters import COPPER_T0_C, CoilParameters


def k_cu_K_per_ohm(coil: CoilParameters) -> float:
    """The observer gain k_cu [K/ohm] of Eq. 14 for a coil."""
    return (COPPER_T0_C + coil.t_ref_C) / coil.r20_ohm


def coil_temperature_C(u_batt_ss_V: float, i_c_ss_A: float, coil: CoilParameters) -> float:
    """Coil temperature [deg C] from steady supply voltage [V] and steady current [A] (Eq. 14)."""
    if not i_c_ss_A > 0:
        raise ValueError(f"steady-state current must be > 0 A (got {i_c_ss_A!r})")
    return k_cu_K_per_ohm(coil) * u_batt_ss_V / i_c_ss_A - COPPER_T0_C
