"""Atomic figure writing shared by the plotting modules: write to a temporary name in
the same folder, then rename, so an interrupted run leaves no half-written figure."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def temporary_path(path: Path) -> Path:
    """A hidden temporary name beside ``path``."""
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def write_atomically(fig: Any, path: Path, write: Callable[[Path], object]) -> Path:
    """Run ``write(tmp)`` on a temporary name beside ``path``, rename it to ``path``, and
    close ``fig`` whatever happens (no half-written file is left behind)."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


def save_figure(fig: Any, path: Path) -> Path:
    """Save ``fig`` to ``path`` atomically and close it."""
    return write_atomically(fig, path, lambda tmp: fig.savefig(tmp, dpi=130,
                                                               bbox_inches="tight"))
