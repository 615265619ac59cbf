"""The solver benchmark: random N-agent unicycle crossing games (MaxEnt-MADG costs).

Two agents start near MaxEnt-MADG's crossing, (-4, 0) heading east and (0, -4) heading
north at 1.33 m/s; N > 2 agents start on a circle of radius 4 heading for its centre.
Start positions, headings and speeds are perturbed per game so every game differs.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from madg.errors import InvalidValueError
from madg.game.game import Game
from madg.game.library import MAXENT_MADG_WEIGHTS, maxent_madg_game
from madg.solve.ilq import GameSolution, SolverSettings, solve_game


def crossing_benchmark_game(
    agents: int = 2,
    batch: int = 500,
    horizon: int = 60,
    seed: int = 0,
    device: str = "cpu",
    dtype: torch.dtype = torch.float64,
) -> tuple[Game, Tensor]:
    """The benchmark's batch of games and initial states (B, 4N)."""
    if agents < 2:
        raise InvalidValueError(f"the crossing benchmark needs >= 2 agents, got {agents}")
    g = torch.Generator().manual_seed(seed)
    if agents == 2:
        base = torch.tensor([[-4.0, 0.0, 1.33, 0.0], [0.0, -4.0, 1.33, math.pi / 2]])
    else:
        ang = torch.arange(agents, dtype=torch.float64) * (2 * math.pi / agents)
        base = torch.stack(
            [4 * torch.cos(ang), 4 * torch.sin(ang), torch.full_like(ang, 1.33), ang + math.pi],
            dim=-1,
        )
    noise = torch.randn(batch, agents, 4, generator=g, dtype=torch.float64)
    scale = torch.tensor([0.3, 0.3, 0.1, 0.05], dtype=torch.float64)
    x0 = (base.unsqueeze(0) + noise * scale).reshape(batch, 4 * agents)
    weights = torch.tensor(
        [MAXENT_MADG_WEIGHTS[2][i % 2] for i in range(agents)], dtype=torch.float64
    )
    x0 = x0.to(device=device, dtype=dtype)
    game = maxent_madg_game(x0, weights.to(device=device, dtype=dtype), horizon=horizon)
    return game, x0


@dataclass(frozen=True)
class SolverBenchmark:
    """Timing of repeated batched solves (seconds are wall-clock, median over runs)."""

    batch: int
    horizon: int
    agents: int
    device: str
    dtype: str
    threads: int
    runs: int
    total_s: float
    total_s_min: float
    per_game_ms: float
    iterations_median: float
    iterations_max: int
    converged_fraction: float

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def run_solver_benchmark(
    agents: int = 2,
    batch: int = 500,
    horizon: int = 60,
    runs: int = 5,
    seed: int = 0,
    device: str = "cpu",
    dtype: torch.dtype = torch.float64,
    settings: SolverSettings | None = None,
) -> SolverBenchmark:
    """Solve the benchmark batch ``runs`` times (after one warm-up) and time it."""
    game, x0 = crossing_benchmark_game(agents, batch, horizon, seed, device, dtype)
    settings = settings or SolverSettings()
    sol: GameSolution = solve_game(game, x0, settings)  # warm-up (allocator, lazy init)
    times = []
    for _ in range(runs):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        sol = solve_game(game, x0, settings)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    total = statistics.median(times)
    return SolverBenchmark(
        batch=batch,
        horizon=horizon,
        agents=agents,
        device=device,
        dtype=str(dtype).replace("torch.", ""),
        threads=torch.get_num_threads(),
        runs=runs,
        total_s=total,
        total_s_min=min(times),
        per_game_ms=1000.0 * total / batch,
        iterations_median=float(sol.iterations.double().median().item()),
        iterations_max=int(sol.iterations.max().item()),
        converged_fraction=float(sol.converged.double().mean().item()),
    )
