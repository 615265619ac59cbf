"""Scenarios: the crossing's statistics, the prior work's data set, the circle, the
population of agent identities."""

from __future__ import annotations

import math

import torch

from madg.data import GenerateSettings, generate
from madg.data.scenarios import (
    SCENARIOS,
    CrossingConfig,
    crossing,
    detour_paths,
    maxent_reference,
    path_controls,
)
from madg.game.dynamics import DoubleIntegrator, Unicycle
from madg.game.library import MAXENT_MADG_X0


def test_crossing_statistics_most_interact_few_collide_goals_reached(crossing_full):
    st = crossing_full.stats
    assert st["generation"]["dropped"] <= 2
    assert st["interaction_rate"] >= 0.6  # their straight paths would collide
    assert st["collision_rate"] <= 0.1
    assert st["goal_reach_rate"] >= 0.9
    assert st["min_distance"]["median"] > 2 * st["radius"]


def test_crossing_geometry_paths_cross_at_a_common_pace():
    cfg = CrossingConfig()
    u = torch.rand(64, 17, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ep = crossing(cfg, u)
    x0 = ep.x0.reshape(64, 2, 4)
    start, goal = x0[..., :2], ep.params["goal"]
    length = (goal - start).norm(dim=-1)
    lo, hi = cfg.path_length
    assert (length >= lo - 1e-9).all() and (length <= hi + 1e-9).all()
    e = (goal - start) / length.unsqueeze(-1)
    cos = (e[:, 0] * e[:, 1]).sum(-1).clamp(-1, 1)
    angle = torch.rad2deg(torch.acos(cos))
    assert (angle >= 60 - 1e-6).all() and (angle <= 120 + 1e-6).all()
    # Initial velocities point along the paths with the configured speeds.
    v0 = x0[..., 2:]
    speed = v0.norm(dim=-1)
    assert (speed <= cfg.initial_speed[1] + 1e-9).all()
    torch.testing.assert_close(v0, speed.unsqueeze(-1) * e)


def test_detour_warm_start_controls_reproduce_the_path():
    start = torch.tensor([[[-3.0, 0.0], [0.0, -3.0]]], dtype=torch.float64)
    goal = -start
    side = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]], dtype=torch.float64)
    T, dt = 30, 0.1
    path = detour_paths(start, goal, side, 0.5, T)
    v0 = torch.zeros(1, 2, 2, dtype=torch.float64)
    u = path_controls(path, v0, dt)
    dyn = DoubleIntegrator(dt)
    x = torch.cat([start, v0], -1)
    xs = [x]
    for t in range(T):
        xs.append(dyn(xs[-1], u[:, t].reshape(1, 2, 2)))
    pos = torch.stack(xs, 1)[..., :2]
    torch.testing.assert_close(pos[:, 1:], path[:, 1 : T + 1], atol=1e-9, rtol=0)
    torch.testing.assert_close(pos[:, -1], goal, atol=1e-9, rtol=0)
    # Mid-way the paths are displaced sideways by the amplitude (agent 0 along +y,
    # agent 1 along -x), and the detour vanishes at both ends.
    assert abs(float(path[0, :, 0, 1].max()) - 0.5) < 0.01
    assert abs(float(path[0, :, 1, 0].min()) + 0.5) < 0.01
    ends = torch.stack([start, start, goal, goal], 1)
    torch.testing.assert_close(path[:, [0, 1, T, T + 1]], ends, atol=1e-12, rtol=0)


def test_maxent_madg_mean_trajectory_matches_the_prior_work():
    """The prior work's crossing: both agents pass near the origin; agent 2, with the
    lower tracking and control weights and the higher collision weight (0.5, 0.5, 10
    against 1, 1, 8), deviates more from its straight reference: it yields."""
    E = 4
    ds = generate(GenerateSettings(scenario="maxent-madg", episodes=E, seed=0))
    assert ds.dynamics == "unicycle" and ds.horizon == 60 and ds.stats["generation"]["dropped"] == 0
    assert torch.equal(ds.states[:, 0].reshape(E, 8)[0],
                       torch.tensor(MAXENT_MADG_X0[2], dtype=torch.float64))
    assert ds.settings["generate"]["mode"] == "receding"
    assert ds.stats["interaction_rate"] == 1.0  # the references meet at the origin
    assert ds.stats["collision_rate"] == 0.0
    mean = ds.states.mean(0)  # (T+1, N, 4)
    p1, p2 = mean[:, 0, :2], mean[:, 1, :2]
    # Agent 1 crosses x = 0 near y = 0 and agent 2 crosses y = 0 near x = 0.
    k1 = int(torch.nonzero(p1[:, 0] >= 0)[0])
    k2 = int(torch.nonzero(p2[:, 1] >= 0)[0])
    assert abs(float(p1[k1, 1])) < 1.0 and abs(float(p2[k2, 0])) < 1.5
    ref = maxent_reference(ds.states[:, 0].reshape(E, 8), 60, ds.dt).reshape(E, 61, 2, 4)
    dev = (ds.states[..., :2] - ref[..., :2]).mean(0).norm(dim=-1).amax(0)  # (N,)
    assert float(dev[1]) > float(dev[0])  # agent 2 yields
    # Negative control: the references themselves collide at t = 3 s.
    gap = (ref[:, 30, 0, :2] - ref[:, 30, 1, :2]).norm(dim=-1)
    assert float(gap.max()) < 0.05


def test_maxent_reference_is_the_zero_control_rollout():
    x0 = torch.tensor([MAXENT_MADG_X0[2]], dtype=torch.float64)
    ref = maxent_reference(x0, 12, 0.1).reshape(1, 13, 2, 4)
    dyn = Unicycle(0.1)
    x = x0.reshape(1, 2, 4)
    for t in range(12):
        x = dyn(x, torch.zeros(1, 2, 2, dtype=torch.float64))
        torch.testing.assert_close(ref[:, t + 1], x)


def test_maxent_random_initial_states_differ_between_episodes():
    ds = generate(GenerateSettings(scenario="maxent-madg", episodes=3, horizon=3,
                                   random_initial=True, seed=2))
    x0 = ds.states[:, 0]
    assert not torch.allclose(x0[0], x0[1])
    base = torch.tensor(MAXENT_MADG_X0[2], dtype=torch.float64).reshape(2, 4)
    assert ((x0[..., :2] - base[:, :2]).abs() <= 0.5 + 1e-12).all()
    fixed = generate(GenerateSettings(scenario="maxent-madg", episodes=2, horizon=3, seed=2))
    assert torch.equal(fixed.states[0, 0], fixed.states[1, 0])


def test_circle_agents_head_for_the_opposite_point():
    ds = generate(GenerateSettings(scenario="circle", agents=3, episodes=2, horizon=15, seed=0))
    assert ds.num_agents == 3 and ds.params["goal"].shape == (2, 3, 2)
    assert ds.params["weights"].shape == (2, 3, 3)
    start = ds.states[:, 0, :, :2]
    r = start.norm(dim=-1)
    assert ((r >= 3.0 - 1e-9) & (r <= 4.0 + 1e-9)).all()
    # Goals opposite their starts (up to the jitter).
    assert ((ds.params["goal"] + start).abs() <= 0.25 + 1e-9).all()
    ang = torch.atan2(start[..., 1], start[..., 0])
    gaps = torch.remainder(ang[:, 1] - ang[:, 0], 2 * math.pi)
    assert ((gaps - 2 * math.pi / 3).abs() < 0.21).all()
    # They move towards their goals.
    goal = ds.params["goal"]
    assert ((ds.states[:, -1, :, :2] - goal).norm(dim=-1) < (start - goal).norm(dim=-1) - 0.5).all()


def test_population_identities_keep_their_weights():
    ds = generate(GenerateSettings(scenario="crossing", episodes=8, horizon=10, population=3,
                                   seed=0))
    ids = ds.agent_ids
    assert ids is not None and ids.shape == (8, 2)
    assert ((ids >= 0) & (ids < 3)).all() and (ids[:, 0] != ids[:, 1]).all()
    w = ds.params["weights"]
    for k in range(3):
        wk = w[ids == k]
        assert wk.shape[0] >= 2
        assert torch.equal(wk, wk[:1].expand_as(wk))
    assert not torch.equal(w[ids == 0][0], w[ids == 1][0])
    # Goals are still drawn per episode.
    assert not torch.allclose(ds.params["goal"][0], ds.params["goal"][1])


def test_every_scenario_is_registered_with_documented_parameters():
    assert set(SCENARIOS) == {"crossing", "maxent-madg", "circle"}
    for sc in SCENARIOS.values():
        cfg = sc.configure()
        assert cfg.horizon == 60 and cfg.dt == 0.1
        assert sc.config_type.__doc__
