"""Small synthetic data sets for the evaluation tests."""

from __future__ import annotations

import math

import torch

from madg.data.dataset import Dataset

F64 = torch.float64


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
