"""Plots of a recording: energies and brake-pulse positions over engine cycles
(like the paper's Fig. 11), from the DBC-decoded frames only."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .recording import DecodedFrame  # noqa: E402

SERIES = {
    # message: signals kept, in order
    "ECU_Energy": ("W_open", "W_close"),
    "ECU_EnergyTrue": ("W_open_true", "W_close_true"),
    "ECU_PulsePattern": ("t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us"),
}


@dataclass
class CylinderSeries:
    """Per-injection values of one cylinder, in the order they were recorded."""

    values: dict[str, list[float]] = field(default_factory=dict)

    def add(self, name: str, value: float) -> None:
        self.values.setdefault(name, []).append(float(value))

    def array(self, name: str) -> np.ndarray:
        return np.asarray(self.values.get(name, []), dtype=float)


def collect(frames: Iterable[DecodedFrame]) -> dict[int, CylinderSeries]:
    """Group the per-injection report signals by cylinder."""
    out: dict[int, CylinderSeries] = {}
    for fr in frames:
        keep = SERIES.get(fr.name or "")
        if keep is None or fr.signals is None or "Cylinder" not in fr.signals:
            continue
        cyl = int(fr.signals["Cylinder"])
        series = out.setdefault(cyl, CylinderSeries())
        for name in keep:
            if name in fr.signals:
                series.add(name, fr.signals[name])
    return out


def plot_recording(series: dict[int, CylinderSeries], out_dir: str | Path) -> list[Path]:
    """Write energies.png and patterns.png; returns the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, stop in zip(axes, ("open", "close")):
        for cyl, s in sorted(series.items()):
            w = s.array(f"W_{stop}")
            if w.size:
                line, = ax.semilogy(np.arange(1, w.size + 1), np.maximum(w, 1e-7), label=f"cyl {cyl}")
            wt = s.array(f"W_{stop}_true")
            if wt.size:
                ax.semilogy(np.arange(1, wt.size + 1), np.maximum(wt, 1e-7), ls=":", color=line.get_color())
        ax.set_title(f"bouncing energy at the {'opening' if stop == 'open' else 'closing'} "
                     "(solid: observer, dotted: true)")
        ax.set_xlabel("injection of that cylinder")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("W [-]")
    axes[0].legend()
    fig.tight_layout()
    path = out_dir / "energies.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
    for ax, name in zip(axes.ravel(), SERIES["ECU_PulsePattern"]):
        for cyl, s in sorted(series.items()):
            v = s.array(name)
            if v.size:
                ax.plot(np.arange(1, v.size + 1), v, label=f"cyl {cyl}")
        ax.set_ylabel(name.replace("_us", " [us]"))
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    for ax in axes[1]:
        ax.set_xlabel("injection of that cylinder")
    fig.suptitle("brake-pulse pattern over the injections (Fig. 11)")
    fig.tight_layout()
    path = out_dir / "patterns.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written
