"""The prepared device check of issue 14: batched solves and one training epoch on a GPU.

Where a GPU is lent (a few minutes of device time), run this one script and record its
JSON lines in BENCHMARKS.md with the card's name:

    .venv/bin/python benchmarks/gpu_check.py --device cuda [--games 10000] [--episodes 500]

It prints one JSON line per measurement:
- ``device``: the card's name, torch and CUDA versions;
- ``solve`` (float64, then float32): one batched solve of ``--games`` crossing games
  (the solver benchmark's games, T = 60) on the device, median of ``--runs`` after a
  warm-up, the converged fraction, and the largest position difference of the first
  100 games against the CPU's float64 solution (the torch path against the compiled
  one: within the solver's tolerance, not bitwise);
- ``train_epoch``: the learned game cost's training on ``--episodes`` crossing episodes
  on the device, seconds per epoch for ``--epochs`` epochs (the first includes CUDA's
  warm-up; the median of the others is the figure).

``--device cpu`` runs the same check on the CPU (the smoke test of this script).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from madg.data.generate import GenerateSettings, generate
from madg.device import check_device
from madg.errors import MadgError
from madg.learn.game_train import GameTrainSettings, train_game_cost
from madg.solve import SolverSettings, solve_game
from madg.solve.benchmark import crossing_benchmark_game


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _solve(device: torch.device, dtype: torch.dtype, games: int, runs: int) -> dict[str, object]:
    game, x0 = crossing_benchmark_game(batch=games, device=str(device), dtype=dtype)
    settings = SolverSettings()
    solve_game(game, x0, settings)  # warm-up (kernels, CUDA context, allocator)
    times = []
    for _ in range(runs):
        _sync(device)
        t = time.perf_counter()
        sol = solve_game(game, x0, settings)
        _sync(device)
        times.append(time.perf_counter() - t)
    first = min(games, 100)
    ref_game, ref_x0 = crossing_benchmark_game(batch=first)
    ref = solve_game(ref_game, ref_x0, settings)
    diff = (sol.states[:first].cpu().double() - ref.states).abs().amax().item()
    seconds = statistics.median(times)
    return {"measure": "solve", "dtype": str(dtype).removeprefix("torch."), "games": games,
            "seconds": seconds, "ms_per_game": 1000 * seconds / games,
            "converged": sol.converged.double().mean().item(),
            "iterations_median": sol.iterations.double().median().item(),
            "max_state_difference_vs_cpu_float64": diff}


def _train_epoch(device: torch.device, episodes: int, epochs: int) -> dict[str, object]:
    data = generate(GenerateSettings(scenario="crossing", episodes=episodes, seed=0))
    stamps = [time.perf_counter()]

    def on_epoch(_metrics: object) -> None:
        _sync(device)
        stamps.append(time.perf_counter())

    train_game_cost(data, GameTrainSettings(epochs=epochs, seed=0), on_epoch=on_epoch,
                    device=device)
    per_epoch = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    later = per_epoch[1:] or per_epoch
    return {"measure": "train_epoch", "episodes": episodes,
            "train_episodes": data.split_subset("train").num_episodes,
            "seconds_per_epoch": per_epoch, "median_after_first_s": statistics.median(later)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--games", type=int, default=10_000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=500, help="crossing episodes generated")
    ap.add_argument("--epochs", type=int, default=3)
    a = ap.parse_args()
    try:
        device = check_device(a.device)
    except MadgError as e:
        sys.exit(f"gpu_check: {e}")
    info: dict[str, object] = {"measure": "device", "device": str(device),
                               "torch": torch.__version__}
    if device.type == "cuda":
        info["name"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    print(json.dumps(info), flush=True)
    for dtype in (torch.float64, torch.float32):
        print(json.dumps(_solve(device, dtype, a.games, a.runs)), flush=True)
    print(json.dumps(_train_epoch(device, a.episodes, a.epochs)), flush=True)


if __name__ == "__main__":
    main()
