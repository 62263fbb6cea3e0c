"""The plant demo: the default injector with and without brake pulses.

Simulates the paper's Fig. 5 operating point (12 V, 9.3 bar, 5.3 ohm hot
coil) without brake pulses (Fig. 6) and with the best brake pulses of
``scripts/landscape.py`` (Fig. 8), prints the bounce figures and writes the
current/lift plot.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table

from ecu_emulator.plant import DrivePattern, OperatingPoint, default_injector, simulate_event

from .plots import plot_transients

#: Best brake pulses at the Fig. 5 point found by scripts/landscape.py [s]
#: (opening t_p, t_b from switch-on; closing t_p, t_b from switch-off).
BEST_BRAKES_S = (1.467e-3, 0.340e-3, 0.970e-3, 0.600e-3)


def run(out_dir: Path, console: Console) -> int:
    """Simulate, print and plot; returns the exit code."""
    params, op = default_injector(), OperatingPoint()
    free = simulate_event(params, op, DrivePattern())
    braked = simulate_event(params, op, DrivePattern().with_brakes(*BEST_BRAKES_S))
    table = Table(title=f"Default CNG injector at {op.u_supply_V:g} V, {op.p_gas_bar:g} bar, "
                        f"{params.coil.resistance_ohm(op.coil_temp_C):.1f} ohm")
    for col in ("", "t_open (ms)", "v_open (m/s)", "n_open", "W_open", "v_close (m/s)", "n_close",
                "W_close"):
        table.add_column(col, justify="right")
    for name, tr in (("no brake pulses", free), ("brake pulses", braked)):
        o, c = tr.first_impact("pole"), tr.first_impact("seat")
        table.add_row(name, f"{o.t_s * 1e3:.3f}", f"{o.v_before_m_s:.3f}", str(len(tr.impacts_at("pole"))),
                      f"{tr.bouncing_energy('pole'):.2e}", f"{abs(c.v_before_m_s):.3f}",
                      str(len(tr.impacts_at("seat"))), f"{tr.bouncing_energy('seat'):.2e}")
    console.print(table)
    ratio = free.bouncing_energy("seat") / free.bouncing_energy("pole")
    console.print(f"switch-off / switch-on bouncing energy without brakes: {ratio:.2f} (paper: about 2)")
    png = plot_transients([free, braked], ["without brake pulses (Fig. 6)", "with brake pulses (Fig. 8)"],
                          out_dir / "transients.png", title="Switch-on and switch-off transients")
    console.print(f"plot written to {png}")
    return 0
