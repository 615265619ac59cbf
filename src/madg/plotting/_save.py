"""Atomic figure writing shared by the plotting modules: write to a temporary name in
the same folder, then rename, so an interrupted run leaves no half-written figure."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def temporary_path(path: Path) -> Path:
    """A hidden temporary name beside ``path``."""
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def save_figure(fig: Any, path: Path) -> Path:
    """Save ``fig`` to ``path`` atomically and close it."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        fig.savefig(tmp, dpi=130, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path
