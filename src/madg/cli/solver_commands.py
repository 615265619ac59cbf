"""Solver commands: ``madg bench solver``."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Literal

from madg.cli.main import Command


@dataclass(frozen=True)
class BenchSolverSettings:
    """Time batched ECE solves of random unicycle crossing games (MaxEnt-MADG costs)."""

    agents: int = 2
    """Number of agents (2: the crossing; more: a circle of agents heading for the centre)."""
    batch: int = 500
    """Games solved together in one call."""
    horizon: int = 60
    """Steps per game (dt = 0.1 s)."""
    runs: int = 5
    """Timed repetitions after one warm-up; the median is reported."""
    seed: int = 0
    """Seed of the random initial states."""
    device: str = "cpu"
    """Torch device, e.g. cpu or cuda."""
    dtype: Literal["float64", "float32"] = "float64"
    """Floating-point precision of the solve."""
    max_iterations: int = 50
    """Most LQ solves per game."""
    tolerance: float = 1e-3
    """Convergence tolerance on the equilibrium residual (the solver's default)."""
    merit: Literal["auto", "max", "l2"] = "auto"
    """What a line-search step must lower (SolverSettings.merit; auto: the max residual
    for two agents, its l2 norm for three or more)."""
    watchdog_after: int | None = None
    """Watchdog steps after this many worsening iterations in a row (0: off; default:
    SolverSettings.watchdog_after's, 3 where the merit is l2 by auto)."""
    threads: int = 0
    """Torch CPU threads (0: torch's default)."""
    json: bool = False
    """Print one JSON line instead of a table."""


def bench_solver(s: BenchSolverSettings) -> int:
    """Benchmark the batched iterative-LQ ECE solver."""
    import torch

    from madg.device import check_device
    from madg.errors import InvalidValueError
    from madg.solve.benchmark import run_solver_benchmark
    from madg.solve.ilq import SolverSettings

    for name, low in (("agents", 2), ("batch", 1), ("horizon", 1), ("runs", 1),
                      ("max_iterations", 1), ("threads", 0), ("watchdog_after", 0)):
        if getattr(s, name) is not None and getattr(s, name) < low:
            raise InvalidValueError(f"{name} must be >= {low}, got {getattr(s, name)}")
    if not 0 < s.tolerance < math.inf:
        raise InvalidValueError(f"tolerance must be a finite number > 0, got {s.tolerance}")
    check_device(s.device)
    if s.threads > 0:
        torch.set_num_threads(s.threads)
    res = run_solver_benchmark(
        agents=s.agents,
        batch=s.batch,
        horizon=s.horizon,
        runs=s.runs,
        seed=s.seed,
        device=s.device,
        dtype=getattr(torch, s.dtype),
        settings=SolverSettings(max_iterations=s.max_iterations, tolerance=s.tolerance,
                                merit=s.merit, watchdog_after=s.watchdog_after),
    )
    if s.json:
        print(json.dumps(res.as_dict()))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title="madg bench solver")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in res.as_dict().items():
        t.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    Console().print(t)
    return 0


@dataclass(frozen=True)
class WarmupSettings:
    """Compile the solver's CPU kernels now (numba caches them; later commands load them)."""

    parallel: bool | None = None
    """Also compile the parallel build (used by solves on two or more torch threads).
    None: where three cores or more are usable, so that it compiles beside the serial
    build's two halves; otherwise its first use compiles it (about 60 s on the 2-core
    host; `madg run`, the tests and the CLI's one-thread commands use the serial build
    only)."""
    processes: int | None = None
    """Child processes compiling at once (None: the usable cores; 1: one build after the
    other in this process)."""


def warmup(s: WarmupSettings) -> int:
    """Compile (or load) every compiled kernel by solving tiny games of each built-in
    model and feature, with the serial build and optionally the parallel one."""
    from madg.solve.warmup import warm_builds

    print("madg warmup: the solver's CPU kernels (numba compiles them on first use: the "
          "serial build takes about 55 s in two processes on two cores, about 75 s in "
          "one; later runs load them from numba's cache)", flush=True)
    warm_builds(s.parallel, s.processes,
                report=lambda line: print(f"madg warmup: {line}", flush=True))
    return 0


COMMANDS = {
    "bench solver": Command(BenchSolverSettings, bench_solver),
    "warmup": Command(WarmupSettings, warmup),
}
