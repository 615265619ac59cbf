"""The memory a generation run needs, estimated before any work (a run that would not fit
is refused with the estimate instead of meeting the kernel's out-of-memory killer)."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from madg.errors import MadgError

if TYPE_CHECKING:
    from madg.data.generate import Plan

_AGENT_DIMS = {"double_integrator": (4, 2), "unicycle": (4, 2)}
"""State and control size of one agent, by the scenario's dynamics name."""
_BASE_BYTES = 500 * 2**20
"""The process itself (Python, torch, h5py) before any episode: about 0.5 GB."""


def estimate_memory(plan: Plan) -> int:
    """Estimated peak bytes of a generation run: the solver's working set for one batch
    (per game and step, every agent's quadratized cost, the dynamics Jacobians, gains and
    value matrices, about 4 copies of each alive at once: measured 16 kB per crossing
    game-step) plus the whole run's states, controls and pre-drawn noise (3 copies while
    the data set is assembled and written) and the process itself."""
    cfg = plan.config
    N, T = int(cfg.num_agents), int(cfg.horizon)
    ni, mi = _AGENT_DIMS.get(plan.scenario.dynamics, (4, 2))
    n, M = N * ni, N * mi
    per_step = 8 * 4 * (N * (n + M) ** 2 + n * (n + M) + N * n * n + M * n + M * M + N * n)
    E = len(plan.episodes)
    batch = min(plan.settings.batch_size or E, E)
    steps = plan.settings.window if plan.mode == "receding" else T
    solver = batch * (steps + 1) * per_step
    data = 3 * 8 * E * (T + 1) * (2 * n + M)
    return _BASE_BYTES + solver + data


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``; else the
    physical memory; None if unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(plan: Plan) -> None:
    """Refuse, before any work, a run whose estimated memory exceeds what is available
    (naming the estimate and how to shrink it) instead of running into the kernel's
    out-of-memory killer or a MemoryError."""
    need, have = estimate_memory(plan), available_memory()
    if have is not None and need > have:
        hint = ("a smaller --batch-size" if (plan.settings.batch_size or len(plan.episodes)) > 1
                else "a shorter --horizon")
        raise MadgError(
            f"this run needs about {_gb(need)} of memory, {_gb(have)} is available; use fewer "
            f"--episodes, {hint}, or --shard I/N and `madg merge`"
        )


def _gb(b: float) -> str:
    return f"{b / 2**30:.3g} GB"
