"""Quality statistics on hand-made trajectories with known answers."""

from __future__ import annotations

import math

import pytest
import torch

from madg.data import Dataset
from madg.data.stats import (
    format_stats,
    pairwise_min_distance,
    quality_stats,
    straight_line_min_distance,
    zero_control_rollout,
)


def _lines(start, end, T=20):
    s = torch.linspace(0, 1, T + 1, dtype=torch.float64)[:, None, None]
    return start + s * (end - start)  # (T+1, N, 2)


def _ds(paths, goals=None, dynamics="unknown"):
    pos = torch.stack(paths)  # (E, T+1, N, 2)
    states = torch.cat([pos, torch.zeros_like(pos)], -1)
    params = {} if goals is None else {"goal": torch.stack(goals)}
    return Dataset(states=states, controls=None, params=params,
                   split=torch.zeros(len(paths), dtype=torch.int64), dt=0.1, dynamics=dynamics,
                   settings={"radius": 0.25})


def test_crossing_and_parallel_agents():
    a0 = torch.tensor([[-2.0, 0.0], [0.0, -2.0]], dtype=torch.float64)
    a1 = -a0
    crossing = _lines(a0, a1)  # both pass the origin at s = 1/2
    b0 = torch.tensor([[-2.0, 0.0], [-2.0, 2.0]], dtype=torch.float64)
    parallel = _lines(b0, b0 + torch.tensor([4.0, 0.0], dtype=torch.float64))  # 2 m apart
    ds = _ds([crossing, parallel], goals=[a1, b0 + torch.tensor([4.0, 0.0], dtype=torch.float64)])
    st = quality_stats(ds)
    dmin = pairwise_min_distance(ds.states[..., :2])
    assert float(dmin[0]) == pytest.approx(0.0, abs=1e-12)
    assert float(dmin[1]) == pytest.approx(2.0)
    assert st["collision_rate"] == 0.5
    assert st["interaction_rate"] == 0.5
    assert st["goal_reach_rate"] == 1.0
    assert st["min_distance"]["max"] == pytest.approx(2.0)
    assert sum(st["min_distance_histogram"]["counts"]) == 2
    assert st["interaction_reference"] == "straight paths to the goals"
    assert any("collision rate" in line for line in format_stats(st))


def test_interaction_is_about_the_paths_without_avoidance():
    """Agents that swerve around each other do not collide but do interact; agents that
    keep clear on their own do neither (a negative control)."""
    T = 40
    s = torch.linspace(0, 1, T + 1, dtype=torch.float64)
    bump = 0.6 * torch.sin(math.pi * s)
    p1 = torch.stack([-2 + 4 * s, -bump], -1)
    p2 = torch.stack([bump, -2 + 4 * s], -1)
    swerve = torch.stack([p1, p2], 1)
    goals = torch.tensor([[2.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    ds = _ds([swerve], goals=[goals])
    st = quality_stats(ds)
    assert st["interaction_rate"] == 1.0 and st["collision_rate"] == 0.0
    far = _lines(torch.tensor([[-2.0, 3.0], [3.0, -2.0]], dtype=torch.float64),
                 torch.tensor([[2.0, 3.0], [3.0, 2.0]], dtype=torch.float64), T)
    st2 = quality_stats(_ds([far], goals=[torch.tensor([[2.0, 3.0], [3.0, 2.0]],
                                                         dtype=torch.float64)]))
    assert st2["interaction_rate"] == 0.0


def test_without_goals_known_dynamics_use_the_zero_control_rollout():
    # Unicycles at (-1, 0) heading east and (0, -1) heading north at 1 m/s meet at the
    # origin after 1 s; the recorded episode has them stop instead.
    x0 = torch.tensor([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 1.0, math.pi / 2]], dtype=torch.float64)
    states = x0.expand(1, 11, 2, 4).clone()
    ds = Dataset(states=states, controls=None, params={}, split=torch.zeros(1, dtype=torch.int64),
                 dt=0.1, dynamics="unicycle")
    roll = zero_control_rollout(ds)
    torch.testing.assert_close(roll[0, 10, :, :2], torch.zeros(2, 2, dtype=torch.float64),
                               atol=1e-12, rtol=0)
    st = quality_stats(ds)
    assert st["interaction_rate"] == 1.0 and st["collision_rate"] == 0.0
    assert st["interaction_reference"] == "zero-control rollouts"


def test_straight_line_distance_closed_form():
    # Perpendicular paths offset in time: agent 2 reaches the crossing at s = 3/4.
    start = torch.tensor([[[-1.0, 0.0], [0.0, -1.5]]], dtype=torch.float64)
    end = torch.tensor([[[1.0, 0.0], [0.0, 0.5]]], dtype=torch.float64)
    # |p1 - p2|^2 = (2s - 1)^2 + (2s - 1.5)^2, minimal at s = 5/8: sqrt(2) * 0.25.
    d = straight_line_min_distance(start, end, points=801)
    assert float(d[0]) == pytest.approx(math.sqrt(2) * 0.25, abs=1e-9)


def test_single_agent_has_no_pairwise_statistics():
    one = torch.zeros(1, 2, dtype=torch.float64)
    ds = _ds([_lines(one, one + 1)])
    st = quality_stats(ds)
    assert st["collision_rate"] is None and st["interaction_rate"] is None
