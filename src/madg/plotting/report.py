"""Figures of the study report: prediction error against horizon for every method, the
online-adaptation error against the number of observed steps k, and every method's ADE
against k with its bootstrap band."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from madg.plotting._save import save_figure  # noqa: E402


def _style(i: int) -> tuple[str, str]:
    """The i-th method's colour and line style: many methods, so colours and line styles
    both vary and no two lines look alike."""
    return f"C{i % 10}", ("-", "--", ":", "-.")[(i // 10) % 4]  # the default cycle's ten


def _finish(fig: Any, ax: Any, xlabel: str, ylabel: str, title: str, path: Path) -> Path:
    """Log y (the errors span orders of magnitude: extrapolation against the oracle),
    labels, grid, the legend beside the axes; saved."""
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error_by_horizon(curves: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Mean position error per step ahead, one line per method (band: +- 1 sd over seeds)."""
    fig, ax = plt.subplots(figsize=(8.0, 5.0))
    drawn = 0
    for method, cs in curves.items():
        if method.startswith("ablation:") or "error_by_horizon" not in cs:
            continue
        arr = np.array(cs["error_by_horizon"], dtype=float)
        if arr.ndim != 2 or arr.size == 0:
            continue
        m, sd = arr.mean(0), arr.std(0)
        steps = np.arange(1, arr.shape[1] + 1)
        colour, style = _style(drawn)
        ax.plot(steps, m, style, color=colour, label=method)
        if arr.shape[0] > 1:
            ax.fill_between(steps, np.maximum(m - sd, 1e-3), m + sd, color=colour, alpha=0.2)
        drawn += 1
    ax.set_ylim(bottom=1e-2)  # the first step is near 0 for the best methods
    return _finish(fig, ax, "steps ahead", "position error (m, log scale)",
                   "Prediction error against horizon (held-out agents; band: +- 1 sd over "
                   "seeds)", path)


def plot_adaptation(curves: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """ADE after fitting the embedding on k observed steps, against the mean embedding."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method, cs in curves.items():
        rows = cs.get("adaptation_k")
        if not rows:
            continue
        arr = np.array(rows, dtype=float)
        ax.plot(arr[:, 0], arr[:, 1], "o-", label=f"{method}: fitted embedding")
        ax.plot(arr[:, 0], arr[:, 2], "s--", label=f"{method}: mean embedding")
    ax.set_xlabel("observed steps k")
    ax.set_ylabel("ADE of steps k+1..T (m)")
    ax.set_title("Online adaptation of new agents' embeddings")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_k_curve(curves: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """ADE of steps k+1..T against the observed steps k, one line per method, the band its
    95 % bootstrap interval over the test episodes (rows [k, ADE, low, high, ...])."""
    fig, ax = plt.subplots(figsize=(8.0, 5.0))
    drawn = 0
    for method, cs in curves.items():
        rows = cs.get("k_curve")
        if not rows:
            continue
        arr = np.array(sorted(rows), dtype=float)
        colour, style = _style(drawn)
        ax.plot(arr[:, 0], arr[:, 1], style, marker="o", color=colour, label=method)
        ax.fill_between(arr[:, 0], np.maximum(arr[:, 2], 1e-3), arr[:, 3], color=colour,
                        alpha=0.2)
        drawn += 1
    return _finish(fig, ax, "observed steps k", "ADE of steps k+1..T (m, log scale)",
                   "Error against k (held-out agents; band: 95 % bootstrap over episodes)",
                   path)
