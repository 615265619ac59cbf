"""MA-IRL: feature counts by hand, weight recovery on an LQ game, goal learning, seeds.

The recovery cases are small, well-conditioned games (double integrators, 3 s horizons,
ECE sampling at temperature 0.1, 50 demonstrations from one initial state) run with the
prior work's step rule (eta_0 = 0.01, decay 0.1, s = Phi_demo / 100, agents in turn).
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from madg.errors import DataError, MadgError
from madg.evaluate.baselines.mairl import (
    Demonstrations,
    MAIRLSettings,
    RolloutSettings,
    feature_counts,
    mairl,
)
from madg.evaluate.metrics import cosine_similarity
from madg.game import (
    Agent,
    ControlEffort,
    DoubleIntegrator,
    FeatureCost,
    Game,
    GoalDistance,
    GoalQuadratic,
    QuadraticCost,
    Speed,
)
from madg.solve import SolverSettings, simulate, solve_game

F64 = torch.float64
DT, T = 0.2, 15
X0 = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]], dtype=F64)
GOALS = torch.tensor([[[2.0, 0.0], [0.0, 2.0]]], dtype=F64)
SOLVER = SolverSettings(temperature=0.1)
NAV_T = 20


@dataclass(frozen=True)
class AxisFormation:
    """(p_i[axis] - p_j[axis] - offset)^2: agent i keeps an offset from agent j along one
    axis (a quadratic coupling, so the game stays LQ)."""

    position: tuple[int, int]
    other: tuple[int, int]
    axis: int
    offset: float
    name: str = "formation"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return (*self.position, *self.other)

    def __call__(self, x, u, t, params):
        d = x[..., self.position[self.axis]] - x[..., self.other[self.axis]] - self.offset
        return d * d


def lq_game(weights: torch.Tensor, goals: torch.Tensor | None) -> Game:
    """Two double integrators: goal-quadratic, control effort, and an axis formation."""
    goals = GOALS if goals is None else goals
    pos = [(0, 1), (4, 5)]
    couple = [(0, -1.5), (1, 1.5)]
    agents, params = [], []
    for i in range(2):
        feats = (GoalQuadratic(position=pos[i]), ControlEffort(control=(2 * i, 2 * i + 1)),
                 AxisFormation(pos[i], pos[1 - i], *couple[i]))
        agents.append(Agent(DoubleIntegrator(DT), FeatureCost(feats), name=f"agent{i}"))
        params.append({"weights": weights[:, i], "goal": goals[:, i].expand(weights.shape[0], 2)})
    return Game(tuple(agents), T, DT, tuple(params))


def nav_game(weights: torch.Tensor, goals: torch.Tensor | None) -> Game:
    """Two double integrators with the paper's goal distance, control effort and speed."""
    goals = GOALS if goals is None else goals
    pos = [(0, 1), (4, 5)]
    agents, params = [], []
    for i in range(2):
        feats = (GoalDistance(position=pos[i]), ControlEffort(control=(2 * i, 2 * i + 1)),
                 Speed(velocity=(4 * i + 2, 4 * i + 3)))
        agents.append(Agent(DoubleIntegrator(DT), FeatureCost(feats), name=f"agent{i}"))
        params.append({"weights": weights[:, i], "goal": goals[:, i].expand(weights.shape[0], 2)})
    return Game(tuple(agents), NAV_T, DT, tuple(params))


def demonstrations(make, true: torch.Tensor, count: int = 50, seed: int = 1) -> Demonstrations:
    game = make(true, None)
    sol = solve_game(game, X0, SOLVER)
    assert bool(sol.converged.all())
    rep = torch.zeros(count, dtype=torch.long)
    gen = torch.Generator().manual_seed(seed)
    roll = simulate(game.select(rep), sol.select(rep), generator=gen)
    return Demonstrations(roll.states.unsqueeze(0), roll.controls.unsqueeze(0))


def settings(iterations: int, **kw) -> MAIRLSettings:
    rollout = RolloutSettings(mode="closed_loop", rollouts=20, control_noise=None, solver=SOLVER)
    return MAIRLSettings(iterations=iterations, rollout=rollout, **kw)


def test_feature_counts_by_hand():
    agent = Agent(DoubleIntegrator(1.0), FeatureCost((GoalQuadratic(position=(0, 1)),
                                                      ControlEffort(control=(0, 1)))))
    w = torch.tensor([[2.0, 3.0]], dtype=F64)
    game = Game((agent,), 2, 1.0, ({"weights": w, "goal": torch.tensor([[1.0, 0.0]], dtype=F64)},))
    u = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]], dtype=F64)
    x = game.rollout(torch.zeros(1, 4, dtype=F64), u)  # p: (0,0), (0,0), (1,0)
    fc = feature_counts(game, x, u, goal_gradient=True)
    # goal: |p - g|^2 at t = 0, 1, 2 -> 1 + 1 + 0; control: |u|^2 at t = 0, 1 -> 1 + 4.
    torch.testing.assert_close(fc.counts, torch.tensor([[[2.0, 5.0]]], dtype=F64))
    # d/dg of 2 |p - g|^2 summed: 2 * 2 (g - p_t) -> (4, 0) + (4, 0) + (0, 0).
    assert fc.goal_gradient is not None and fc.goal_gradient_norm is not None
    torch.testing.assert_close(fc.goal_gradient, torch.tensor([[[8.0, 0.0]]], dtype=F64))
    torch.testing.assert_close(fc.goal_gradient_norm, torch.tensor([[8.0]], dtype=F64))


def test_recovers_weights_on_an_lq_game():
    true = torch.tensor([[[2.0, 0.25, 0.5], [1.5, 0.3, 0.8]]], dtype=F64)
    demos = demonstrations(lq_game, true)
    init = torch.ones(2, 3, dtype=F64)
    assert (cosine_similarity(init, true) < 0.9).all()  # the start fails the check
    res = mairl(demos, lq_game, init, settings(20))
    cos = cosine_similarity(res.weights, true)
    assert (cos > 0.99).all(), (res.weights, cos)
    assert res.weight_history.shape == (21, 1, 2, 3) and res.mismatch.shape == (20, 1, 2, 3)
    assert (res.weights >= 0).all() and res.feature_names == ("goal_quadratic",
                                                              "control_effort", "formation")
    assert float(res.mismatch[-1].abs().max()) < 0.1 < float(res.mismatch[0].abs().max())


def test_learns_goals_that_plain_mairl_cannot():
    true = torch.tensor([[[2.0, 0.25, 0.5], [1.5, 0.3, 0.3]]], dtype=F64)
    demos = demonstrations(nav_game, true)
    wrong = GOALS + torch.tensor([[0.6, -0.5], [-0.5, 0.6]], dtype=F64)
    init = torch.ones(2, 3, dtype=F64)
    # One set of rollouts updates both agents (their costs are independent here); the
    # in-turn schedule is exercised by the weight-recovery test.
    res = mairl(demos, nav_game, init, settings(25, learn_goals=True, schedule="simultaneous"),
                initial_goals=wrong)
    assert res.goals is not None and res.goal_history is not None
    # From 0.78 m off and cosines of 0.76 / 0.78, 25 iterations reach about 0.05 m and
    # 0.98-0.996 over seeds; the thresholds leave room for the rollout noise.
    err = (res.goals - GOALS).norm(dim=-1)
    assert (err < 0.15).all(), res.goals
    assert (cosine_similarity(res.weights, true) > 0.97).all(), res.weights
    # The prior work's blind spot: the same algorithm given the wrong goals cannot match
    # the demonstrations, and its weights are far off.
    blind = mairl(demos, nav_game, init, settings(10, schedule="simultaneous"),
                  initial_goals=wrong)
    assert blind.goals is None
    assert (cosine_similarity(blind.weights, true) < 0.9).all(), blind.weights


def test_same_seed_same_result():
    true = torch.tensor([[[2.0, 0.25, 0.5], [1.5, 0.3, 0.8]]], dtype=F64)
    demos = demonstrations(lq_game, true, count=10)
    init = torch.ones(2, 3, dtype=F64)
    a = mairl(demos, lq_game, init, settings(2, seed=5))
    b = mairl(demos, lq_game, init, settings(2, seed=5))
    c = mairl(demos, lq_game, init, settings(2, seed=6))
    assert torch.equal(a.weight_history, b.weight_history)
    assert not torch.equal(a.weight_history, c.weight_history)


def test_fixed_features_keep_their_weights():
    true = torch.tensor([[[2.0, 0.25, 0.5], [1.5, 0.3, 0.8]]], dtype=F64)
    demos = demonstrations(lq_game, true, count=10)
    init = torch.ones(2, 3, dtype=F64)
    res = mairl(demos, lq_game, init, settings(2, fixed_features=("control_effort",)))
    assert (res.weight_history[:, :, :, 1] == 1.0).all()
    assert not (res.weight_history[:, :, :, 0] == 1.0).all()


def test_bad_input():
    true = torch.tensor([[[2.0, 0.25, 0.5], [1.5, 0.3, 0.8]]], dtype=F64)
    demos = demonstrations(lq_game, true, count=4)
    moved = demos.states.clone()
    moved[:, 1, :, 0] += 1.0
    with pytest.raises(DataError, match="initial state"):
        Demonstrations(moved, demos.controls)
    with pytest.raises(ValueError):
        RolloutSettings(mode="open_loop")

    def quadratic(w, g):
        cost = QuadraticCost(Q=torch.eye(8, dtype=F64), R=torch.eye(4, dtype=F64))
        dyn = DoubleIntegrator(DT)
        return Game((Agent(dyn, cost), Agent(dyn, cost)), T, DT)

    with pytest.raises(MadgError, match="feature costs"):
        mairl(demos, quadratic, torch.ones(2, 3, dtype=F64), settings(1))


def test_prior_goals_lie_ahead_at_the_populations_distance():
    from madg.evaluate.baselines import prior_goals
    from madg.testing import straight_line_data

    data = straight_line_data(episodes=8, horizon=20, split=[0, 0, 0, 0, 0, 2, 2, 2])
    k = 5
    obs = data.states[5:, : k + 1]
    goals = prior_goals(data, obs)
    train = data.states[:5]
    dist = (train[:, -1, :, :2] - train[:, k, :, :2]).norm(dim=-1).median()
    ahead = goals - obs[:, -1, :, :2]
    torch.testing.assert_close(ahead.norm(dim=-1), dist.expand(3, 2))
    v = obs[:, -1, :, 2:4]  # double-integrator velocity: the direction of motion
    cos = (ahead * v).sum(-1) / (ahead.norm(dim=-1) * v.norm(dim=-1))
    torch.testing.assert_close(cos, torch.ones_like(cos))
    # Without training episodes it does not peek at the evaluated episodes' futures.
    alone = straight_line_data(episodes=3, horizon=20, split=[2, 2, 2])
    g2 = prior_goals(alone, alone.states[:, : k + 1])
    torch.testing.assert_close(g2, alone.states[:, -1, :, :2])  # straight lines: exact


def test_prior_start_reuses_the_inverse_games_prior_and_beats_the_heading_rule():
    """MA-IRL's goal learning starts from the inverse games' empirical prior: on held-out
    crossing agents after k = 10 steps its goals lie nearer the true ones than the
    heading rule's, and its weights are the prior's mean; a data set without training
    parameters has no prior (None: the heading rule is used)."""
    from madg.data.generate import GenerateSettings, generate
    from madg.evaluate.baselines.mairl_predictor import prior_goals, prior_start
    from madg.inverse.known import empirical_prior

    data = generate(GenerateSettings(scenario="crossing", episodes=40, seed=5))
    k = 10
    held = torch.nonzero(data.split != 0).flatten()
    obs = data.states[held, : k + 1]
    start = prior_start(data, obs)
    assert start is not None
    goals, weights = start
    true = data.params["goal"][held].to(goals)
    err_prior = (goals - true).norm(dim=-1).median()
    err_heading = (prior_goals(data, obs) - true).norm(dim=-1).median()
    assert err_prior < err_heading and err_prior < 0.5  # 0.37 m against 0.41 m
    mean_w = empirical_prior(data, k).mean[2:].exp()
    torch.testing.assert_close(weights, mean_w.to(weights).expand_as(weights))
    no_params = data.subset(held)  # no training split: no prior
    assert prior_start(no_params, no_params.states[:, : k + 1]) is None
