"""PNG plots of simulated or measured events (like the paper's Figs. 6 and 8)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_transients(traces: Sequence, labels: Sequence[str], path: str | Path, title: str = "") -> Path:
    """Drive, coil current and needle lift over time for each trace, one column per trace.

    ``traces`` are plant ``Trace`` objects (t_s, drive, i_coil_A, lift_m).
    """
    path = Path(path)
    fig, axes = plt.subplots(3, len(traces), figsize=(6 * len(traces), 7), sharex=True,
                             squeeze=False, gridspec_kw={"height_ratios": [1, 2, 2]})
    for col, (tr, label) in enumerate(zip(traces, labels)):
        t_ms = tr.t_s * 1e3
        axes[0, col].step(t_ms, tr.drive == 1, where="post", color="k")
        axes[0, col].set_ylabel("supply on")
        axes[0, col].set_title(label)
        axes[1, col].plot(t_ms, tr.i_coil_A, color="tab:blue")
        axes[1, col].set_ylabel("coil current [A]")
        axes[2, col].plot(t_ms, tr.lift_m * 1e3, color="tab:red")
        axes[2, col].set_ylabel("needle lift [mm]")
        axes[2, col].set_xlabel("time after switch-on [ms]")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
