"""Plots shared by `gspd bench compare` and the run reports (matplotlib, offline only)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .config import AXES


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def time_histories(runs: Mapping[str, "object"], path: Path, title: str = "") -> Path:
    """Per axis: reference and attitude of every run (deg), and the servo commands (deg)."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    first = next(iter(runs.values()))
    for i, a in enumerate(AXES):
        ax = axes[i]
        ax.plot(first.t, np.degrees(first.reference[:, i]), "k--", lw=1.2, label="reference")
        ax.plot(first.t, np.degrees(first.base[:, i]), color="0.7", lw=1.0, label="base (disturbance)")
        for name, r in runs.items():
            ax.plot(r.t, np.degrees(r.attitude[:, i]), lw=0.9, label=name)
        ax.set_ylabel(f"{a} (deg)")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=8, loc="upper right")
    for name, r in runs.items():
        axes[3].plot(r.t, np.degrees(r.command[:, 0]), lw=0.8, label=name)
    axes[3].set_ylabel("pitch servo command (deg)")
    axes[3].set_xlabel("t (s)")
    axes[3].grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
