"""Training throughput of the learned model (issue 4's speed target).

Measures, on 500 training episodes of the ``crossing`` scenario (60 steps, 2 agents:
60,000 agent-steps per epoch) with the default model and every loss term on:

* seconds per training pass over all windows (median of several epochs) and
  agent-steps per second;
* seconds per full epoch (training pass + the validation protocol);
* with ``--full``, a complete training run to early stopping (wall-clock time).

Targets on the 2-core CPU: one epoch <= 2 s, a complete run <= 5 minutes; the paper's
prototype spends about 124 s per pass over 500 trajectories.

Data: 625 episodes of ``madg.data.generate``'s ``crossing`` scenario (seed 0; the
default split gives 500 train, 62 val, 63 test episodes), cached in the temp folder;
a built-in generator of the same structure stands in where the data stage is absent.
Usage::

    python benchmarks/bench_train.py [--epochs 5] [--threads 2] [--full] [--preset default]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from madg.data.dataset import Dataset


def make_crossing(train: int = 500, val: int = 50, test: int = 50, horizon: int = 60,
                  seed: int = 0) -> Dataset:
    """Two double integrators crossing (agent 1 west to east, agent 2 south to north),
    starts, goals and weights jittered per episode, the paper's costs plus a small
    control effort, sampled from the ECE policy."""
    from madg.game.library import navigation_game
    from madg.solve import SolverSettings, simulate, solve_game

    g = torch.Generator().manual_seed(seed)
    E, N = train + val + test, 2
    f64 = torch.float64
    start = torch.tensor([[-3.0, 0.0], [0.0, -3.0]], dtype=f64)
    goal = torch.tensor([[3.0, 0.0], [0.0, 3.0]], dtype=f64)
    starts = start + 0.5 * torch.randn(E, N, 2, generator=g, dtype=f64)
    goals = goal + 0.5 * torch.randn(E, N, 2, generator=g, dtype=f64)
    base_w = torch.tensor([1.0, 0.5, 1.0], dtype=f64)
    weights = base_w * torch.exp(0.3 * torch.randn(E, N, 3, generator=g, dtype=f64))
    game = navigation_game(goals, weights, horizon=horizon, dt=0.1, control_effort=0.5)
    x0 = torch.zeros(E, N, 4, dtype=f64)
    x0[..., :2] = starts
    sol = solve_game(game, x0.reshape(E, N * 4), SolverSettings(temperature=0.05))
    roll = simulate(game, sol, generator=g)
    split = torch.cat([torch.zeros(train), torch.ones(val), torch.full((test,), 2)]).long()
    return Dataset(
        states=roll.states.reshape(E, horizon + 1, N, 4),
        controls=roll.controls.reshape(E, horizon, N, 2),
        params={"goal": goals, "weights": weights}, split=split, dt=0.1,
        dynamics="double_integrator", scenario="crossing",
        weight_names=("goal_distance", "inverse_distance", "acceleration_norm"), seed=seed,
    )


def crossing_data(seed: int, cache: Path | None) -> Dataset:
    """625 crossing episodes (the 0.8/0.1/0.1 split gives 500 train episodes), from the
    data stage's generator when it exists, else :func:`make_crossing`."""
    if cache is not None and cache.exists():
        return torch.load(cache, weights_only=False)  # type: ignore[no-any-return]
    try:
        from madg.data.generate import GenerateSettings, generate
    except ImportError:
        ds = make_crossing(500, 62, 63, seed=seed)
    else:
        ds = generate(GenerateSettings(scenario="crossing", episodes=625, seed=seed))
    if cache is not None:
        torch.save(ds, cache)
    return ds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=5, help="timed epochs (median reported)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--config", type=str, default=None, help="JSON overrides")
    ap.add_argument("--full", action="store_true", help="also time a run to early stopping")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "madg_crossing_625.pt")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    from dataclasses import replace

    from madg.learn.config import merge
    from madg.learn.presets import preset
    from madg.learn.train import train

    t0 = time.perf_counter()
    data = crossing_data(0, a.cache)
    print(f"data: {data.num_episodes} episodes ({int((data.split == 0).sum())} train) of "
          f"{data.horizon} steps, {data.num_agents} agents ({time.perf_counter() - t0:.1f} s)")
    cfg = preset(a.preset)
    if a.config:
        cfg = merge(cfg, json.loads(a.config))
    cfg = replace(cfg, device=a.device)
    agent_steps = int((data.split == 0).sum()) * data.horizon * data.num_agents
    timed = replace(cfg, epochs=a.epochs + 1, patience=0)
    res = train(data, timed)
    passes = [r["seconds"] for r in res.history[1:]]
    train_pass = [r["train_seconds"] for r in res.history[1:]]
    out = {
        "threads": torch.get_num_threads(), "device": a.device, "preset": a.preset,
        "agent_steps_per_epoch": agent_steps,
        "epoch_seconds_median": statistics.median(passes),
        "train_pass_seconds_median": statistics.median(train_pass),
        "agent_steps_per_second": agent_steps / statistics.median(train_pass),
        "epochs_timed": len(passes),
    }
    print(f"epoch (train pass + validation): {out['epoch_seconds_median']:.2f} s median of "
          f"{len(passes)}; train pass {out['train_pass_seconds_median']:.2f} s = "
          f"{out['agent_steps_per_second']:,.0f} agent-steps/s")
    if a.full:
        t = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            full = train(data, cfg, Path(d) / "run")
        out["full_run_seconds"] = time.perf_counter() - t
        out["full_run_epochs"] = full.epochs
        out["full_run_stopped"] = full.stopped
        best = full.history[full.best_epoch - 1]
        out["full_run_best"] = {k: best[k] for k in ("epoch", "val_ade", "val_fde", "val_dynamics")}
        print(f"complete run: {out['full_run_seconds']:.1f} s, {full.epochs} epochs "
              f"({full.stopped}); best epoch {full.best_epoch}: val_ade {best['val_ade']:.4f}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
