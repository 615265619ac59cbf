"""Builders of small synthetic data sets and models for tests and examples.

Shared by the test suites of every stage (and usable from a notebook), so no test
module imports another's. Each builder is seeded: same arguments, same tensors.

* :func:`goal_seeking` - double integrators steering to private goals with a PD law,
  pushed apart by a short-range repulsion, plus control noise (known dynamics, exact
  controls; each agent's behaviour is set by its goal and gain, the private parameters
  the embeddings must capture).
* :func:`navigation` - the paper's navigation game solved by the ECE solver and
  sampled from its policy (a handful of short episodes).
* :func:`straight_line_data` - agents on straight lines at constant speed (the
  evaluation tests' closed-form case: constant velocity predicts them exactly).
* :func:`small_model`, :func:`batch_of` - a tiny model for a data set and a random
  batch of its training windows.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

from madg.data.dataset import Dataset
from madg.game.dynamics import DoubleIntegrator

if TYPE_CHECKING:
    from madg.learn.model import MADGModel
    from madg.learn.windows import Batch, Episodes

F64 = torch.float64

__all__ = ["batch_of", "goal_seeking", "navigation", "small_model", "split_of",
           "straight_line_data"]


def split_of(E: int, val: float = 0.2, test: float = 0.2) -> torch.Tensor:
    """(E,) split labels: train first, then ``val`` and ``test`` fractions (at least one
    validation episode, and one test episode when ``test`` > 0)."""
    n_val, n_test = max(1, round(val * E)), max(1, round(test * E)) if test > 0 else 0
    split = torch.zeros(E, dtype=torch.long)
    split[E - n_val - n_test : E - n_test] = 1
    if n_test:
        split[E - n_test :] = 2
    return split


def goal_seeking(
    E: int = 30,
    T: int = 20,
    N: int = 2,
    seed: int = 0,
    noise: float = 0.2,
    dt: float = 0.1,
    controls: bool = True,
    val: float = 0.2,
    test: float = 0.2,
    identities: int | None = None,
) -> Dataset:
    """Agents i with private goal g_i (E, N, 2) and gain k_i: u = k (g - p) - 2 sqrt(k) v
    + repulsion from the others + N(0, noise^2). With ``identities`` P, the agents come
    from a population of P individuals (goal and gain fixed per individual, agent_ids
    set)."""
    g = torch.Generator().manual_seed(seed)
    dyn = DoubleIntegrator(dt)
    goals = 2.0 * torch.rand(E, N, 2, generator=g, dtype=torch.float64) - 1.0
    gain = 1.0 + 2.0 * torch.rand(E, N, 1, generator=g, dtype=torch.float64)
    ids = None
    if identities is not None:
        pop_goal = 2.0 * torch.rand(identities, 2, generator=g, dtype=torch.float64) - 1.0
        pop_gain = 1.0 + 2.0 * torch.rand(identities, 1, generator=g, dtype=torch.float64)
        ids = torch.stack([torch.randperm(identities, generator=g)[:N] for _ in range(E)])
        goals, gain = pop_goal[ids], pop_gain[ids]
    x = torch.zeros(E, N, 4, dtype=torch.float64)
    x[..., :2] = 2.0 * torch.rand(E, N, 2, generator=g, dtype=torch.float64) - 1.0
    xs, us = [x], []
    for _ in range(T):
        p, v = x[..., :2], x[..., 2:]
        u = gain * (goals - p) - 2.0 * gain.sqrt() * v
        if N > 1:
            d = p.unsqueeze(2) - p.unsqueeze(1)  # (E, N, N, 2): p_i - p_j
            r2 = (d * d).sum(-1, keepdim=True) + 0.05
            u = u + (0.3 * d / r2**1.5).sum(2)
        u = u + noise * torch.randn(E, N, 2, generator=g, dtype=torch.float64)
        x = dyn(x, u)
        xs.append(x)
        us.append(u)
    return Dataset(
        states=torch.stack(xs, 1), controls=torch.stack(us, 1) if controls else None,
        params={"goal": goals, "weights": gain}, split=split_of(E, val, test), dt=dt,
        dynamics="double_integrator", scenario="goal-seeking", weight_names=("gain",),
        seed=seed, agent_ids=ids,
    )


def navigation(E: int = 8, T: int = 12, seed: int = 0) -> Dataset:
    """The paper's navigation game (two double integrators crossing), ECE-sampled."""
    from madg.game.library import navigation_game
    from madg.solve import SolverSettings, simulate, solve_game

    g = torch.Generator().manual_seed(seed)
    N = 2
    start = torch.tensor([[-2.0, 0.0], [0.0, -2.0]], dtype=torch.float64)
    goal = torch.tensor([[2.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    starts = start + 0.3 * torch.randn(E, N, 2, generator=g, dtype=torch.float64)
    goals = goal + 0.3 * torch.randn(E, N, 2, generator=g, dtype=torch.float64)
    weights = torch.tensor([1.0, 0.5, 1.0], dtype=torch.float64).expand(E, N, 3).clone()
    game = navigation_game(goals, weights, horizon=T, dt=0.1, control_effort=0.5)
    x0 = torch.zeros(E, N, 4, dtype=torch.float64)
    x0[..., :2] = starts
    x0 = x0.reshape(E, N * 4)
    sol = solve_game(game, x0, SolverSettings(max_iterations=30, temperature=0.05))
    roll = simulate(game, sol, generator=g)
    return Dataset(
        states=roll.states.reshape(E, T + 1, N, 4), controls=roll.controls.reshape(E, T, N, 2),
        params={"goal": goals, "weights": weights}, split=split_of(E, 0.25, 0.0), dt=0.1,
        dynamics="double_integrator", scenario="crossing", weight_names=(
            "goal_distance", "inverse_distance", "acceleration_norm"), seed=seed,
    )


def small_model(data: Dataset, dtype: torch.dtype = torch.float64,
                **model: Any) -> tuple[MADGModel, Episodes]:
    """A tiny model for ``data``'s train split and its prepared train episodes."""
    from madg.learn.config import ModelConfig
    from madg.learn.model import MADGModel, compute_stats
    from madg.learn.windows import build_spec, prepare

    cfg = ModelConfig(**{"policy_hidden": 16, "policy_layers": 1, "cost_hidden": 16,
                         "cost_layers": 2, "dynamics_hidden": 16, "dynamics_layers": 1,
                         "embedding_dim": 3, **model})
    train = data.split_subset("train")
    spec = build_spec(train, cfg)
    episodes = prepare(train, spec, True, dtype, "cpu")
    stats = compute_stats(episodes.states, episodes.controls, spec.dynamics, spec.dt,
                          spec.control_dim)
    torch.manual_seed(0)
    return MADGModel(cfg, spec, stats).to(dtype), episodes


def batch_of(episodes: Episodes, size: int = 64, length: int = 1, seed: int = 0) -> Batch:
    """A random batch of windows."""
    from madg.learn.windows import gather, window_starts

    ep, t0 = window_starts(episodes.num_episodes, episodes.horizon, length)
    idx = torch.randperm(ep.numel(), generator=torch.Generator().manual_seed(seed))[:size]
    return gather(episodes, ep[idx], t0[idx], length)


def straight_line_data(
    episodes: int = 6,
    horizon: int = 20,
    agents: int = 2,
    dt: float = 0.1,
    dynamics: str = "double_integrator",
    split: list[int] | None = None,
    seed: int = 0,
) -> Dataset:
    """Agents moving on straight lines at constant speed from random starts: the
    double integrator's (x, y, vx, vy) or the unicycle's (x, y, v, theta) states, zero
    controls, goals at the final positions."""
    g = torch.Generator().manual_seed(seed)
    p0 = 4 * torch.rand(episodes, agents, 2, generator=g, dtype=F64) - 2
    speed = 0.5 + torch.rand(episodes, agents, generator=g, dtype=F64)
    heading = 2 * math.pi * torch.rand(episodes, agents, generator=g, dtype=F64)
    v = torch.stack([speed * torch.cos(heading), speed * torch.sin(heading)], dim=-1)
    t = torch.arange(horizon + 1, dtype=F64) * dt
    pos = p0.unsqueeze(1) + t[None, :, None, None] * v.unsqueeze(1)  # (E, T+1, N, 2)
    if dynamics == "double_integrator":
        rest = v.unsqueeze(1).expand_as(pos)
    else:
        rest = torch.stack([speed, heading], dim=-1).unsqueeze(1).expand_as(pos)
    states = torch.cat([pos, rest], dim=-1)
    if split is None:
        split = [0] * (episodes - 3) + [1] + [2, 2]
    return Dataset(
        states=states,
        controls=torch.zeros(episodes, horizon, agents, 2, dtype=F64),
        params={
            "goal": pos[:, -1].clone(),
            "weights": torch.ones(episodes, agents, 3, dtype=F64),
        },
        split=torch.tensor(split, dtype=torch.long),
        dt=dt,
        dynamics=dynamics,
        scenario="synthetic",
        settings={"radius": 0.2},
    )
