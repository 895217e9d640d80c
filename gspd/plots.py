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


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def time_histories(runs: Mapping[str, "object"], path: Path, title: str = "", time_label: str = "t (s)") -> Path:
    """Per axis: reference and attitude of every run (deg), and the servo commands (deg)."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    first = next(iter(runs.values()))
    for i, a in enumerate(AXES):
        ax = axes[i]
        ax.plot(first.t, np.degrees(first.reference[:, i]), "k--", lw=1.2, label="reference")
        if first.base is not None:  # a recording from before telemetry carried the base has none
            ax.plot(first.t, np.degrees(first.base[:, i]), color="0.7", lw=1.0, label="base (disturbance)")
        for name, r in runs.items():
            ax.plot(r.t, np.degrees(r.attitude[:, i]), lw=0.9, label=name)
        ax.set_ylabel(f"{a} (deg)")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=8, loc="upper right")
    for name, r in runs.items():
        axes[3].plot(r.t, np.degrees(r.command[:, 0]), lw=0.8, label=name)
    axes[3].set_ylabel("pitch servo command (deg)")
    axes[3].set_xlabel(time_label)
    axes[3].grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def compare_grid(runs: Mapping[str, "object"], rms: Mapping[str, Mapping[str, float]], path: Path, title: str) -> Path:
    """Small multiples: one panel per axis (rows) and configuration (columns) with the tracking error
    (attitude − reference, deg) on a shared scale and its RMS, the figure the compare table ranks."""
    plt = _plt()
    names = list(runs)
    fig, axes = plt.subplots(3, len(names), figsize=(2.6 * len(names), 7), sharex=True, sharey="row", squeeze=False)
    for j, name in enumerate(names):
        r = runs[name]
        for i, a in enumerate(AXES):
            ax = axes[i][j]
            ax.plot(r.t, np.degrees(r.attitude[:, i] - r.reference[:, i]), lw=0.7)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(f"{name}: {a} RMS {rms[name][a]:.2f}°", fontsize=8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(f"{a} error (deg)")
            if i == 2:
                ax.set_xlabel("t (s)")
    fig.suptitle(title)
    return _save(fig, path)


def commands_pulses(run, path: Path, time_label: str = "t (s)") -> Path:
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i, a in enumerate(AXES):
        axes[0].plot(run.t, np.degrees(run.command[:, i]), lw=0.8, label=a)
        axes[1].plot(run.t, run.pulses[:, i], lw=0.8, label=a)
    axes[0].set_ylabel("servo command (deg)")
    axes[1].set_ylabel("pulse (µs)")
    axes[1].set_xlabel(time_label)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def timing_histogram(compute_us, jitter_us, path: Path) -> Path:
    """Log-spaced bins over the range the data span (not a fixed 0.1 µs – 100 ms)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    series = [(n, np.asarray(v, dtype=float)) for n, v in (("compute", compute_us), ("start jitter", jitter_us))]
    series = [(n, v[np.isfinite(v) & (v > 0)]) for n, v in series]
    data = np.concatenate([v for _, v in series]) if series else np.zeros(0)
    if data.size:
        lo, hi = data.min() * 0.8, data.max() * 1.25
        bins = np.logspace(np.log10(lo), np.log10(hi), 60)
        for name, v in series:
            if v.size:
                ax.hist(v, bins=bins, alpha=0.6, label=f"{name}: p50 {np.percentile(v, 50):.0f} µs, p99 {np.percentile(v, 99):.0f} µs")
        ax.set_xlim(lo, hi)
    ax.set_xscale("log")
    ax.set_xlabel("µs")
    ax.set_ylabel("ticks")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


MODES = ("STARTING", "RUNNING", "DEGRADED", "SAFE", "STOPPING")


def mode_timeline(t, modes, faults, path: Path, time_label: str = "t (s)") -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 3))
    y = [MODES.index(m) if m in MODES else -1 for m in modes]
    ax.step(t, y, where="post", lw=1.5)
    f = np.asarray(faults) != 0
    if f.any():
        ax.plot(np.asarray(t)[f], np.full(f.sum(), len(MODES) - 0.6), "r|", ms=8, label="fault flags set")
        ax.legend(fontsize=8, loc="upper right")
    ax.set_yticks(range(len(MODES)), MODES)
    ax.set_ylim(-0.5, len(MODES) - 0.2)
    ax.set_xlabel(time_label)
    ax.grid(alpha=0.3)
    return _save(fig, path)
