"""The game model: layout (slices), joint step and rollout, validation, parameters, and
the ready-made games of madg.game.library."""

from __future__ import annotations

import math

import pytest
import torch

from madg.errors import NonFiniteError, ShapeError
from madg.game import (
    Agent,
    DoubleIntegrator,
    FeatureCost,
    Game,
    LinearDynamics,
    QuadraticCost,
    Unicycle,
)
from madg.game.library import (
    MAXENT_MADG_FEATURES,
    MAXENT_MADG_WEIGHTS,
    MAXENT_MADG_X0,
    PAPER_FEATURES,
    maxent_madg_game,
    navigation_game,
)

F64 = torch.float64


def _zero_cost(n, M):
    return QuadraticCost(Q=torch.zeros(n, n, dtype=F64), R=torch.eye(M, dtype=F64))


def _hetero_game(horizon=3):
    """Agents with state/control sizes (2, 1), (3, 2), (4, 2)."""
    gen = torch.Generator().manual_seed(0)
    d1 = LinearDynamics(torch.randn(2, 2, generator=gen, dtype=F64),
                        torch.randn(2, 1, generator=gen, dtype=F64))
    d2 = LinearDynamics(torch.randn(3, 3, generator=gen, dtype=F64),
                        torch.randn(3, 2, generator=gen, dtype=F64))
    d3 = DoubleIntegrator(dt=0.1)
    cost = _zero_cost(9, 5)
    return Game(agents=(Agent(d1, cost), Agent(d2, cost), Agent(d3, cost)), horizon=horizon,
                dt=0.1)


def test_layout_of_heterogeneous_agents():
    g = _hetero_game()
    assert g.num_agents == 3
    assert g.state_dims == (2, 3, 4) and g.control_dims == (1, 2, 2)
    assert (g.state_dim, g.control_dim) == (9, 5)
    assert g.state_slices == (slice(0, 2), slice(2, 5), slice(5, 9))
    assert g.control_slices == (slice(0, 1), slice(1, 3), slice(3, 5))
    assert g.position_indices(2) == (5, 6)
    assert g.batch_size == 1


def test_step_applies_each_agent_to_its_own_slices():
    g = _hetero_game()
    x = torch.randn(4, 9, dtype=F64)
    u = torch.randn(4, 5, dtype=F64)
    nxt = g.step(x, u)
    for a, xs, us in zip(g.agents, g.state_slices, g.control_slices, strict=True):
        torch.testing.assert_close(nxt[:, xs], a.dynamics(x[:, xs], u[:, us]), rtol=0, atol=0)


def test_shared_dynamics_step_equals_per_agent_step():
    f = Unicycle(dt=0.1)
    cost = _zero_cost(12, 6)
    g = Game(agents=tuple(Agent(f, cost) for _ in range(3)), horizon=2, dt=0.1)
    x = torch.randn(5, 12, dtype=F64)
    u = torch.randn(5, 6, dtype=F64)
    parts = [f(x[:, 4 * i : 4 * i + 4], u[:, 2 * i : 2 * i + 2]) for i in range(3)]
    expected = torch.cat(parts, -1)
    torch.testing.assert_close(g.step(x, u), expected, rtol=0, atol=1e-15)


def test_rollout_is_repeated_steps():
    g = _hetero_game(horizon=4)
    x0 = torch.randn(2, 9, dtype=F64)
    U = torch.randn(2, 4, 5, dtype=F64)
    xs = g.rollout(x0, U)
    assert xs.shape == (2, 5, 9)
    x = x0
    for t in range(4):
        torch.testing.assert_close(xs[:, t], x, rtol=0, atol=0)
        x = g.step(x, U[:, t])
    torch.testing.assert_close(xs[:, 4], x, rtol=0, atol=0)


def test_game_validation():
    a = Agent(DoubleIntegrator(dt=0.1), _zero_cost(4, 2))
    with pytest.raises(ValueError, match="at least one agent"):
        Game(agents=(), horizon=3, dt=0.1)
    with pytest.raises(ValueError, match="horizon"):
        Game(agents=(a,), horizon=0, dt=0.1)
    with pytest.raises(ValueError, match="dt"):
        Game(agents=(a,), horizon=3, dt=0.0)
    with pytest.raises(ValueError, match="dt=0.2"):
        Game(agents=(Agent(DoubleIntegrator(dt=0.2), _zero_cost(4, 2)),), horizon=3, dt=0.1)
    with pytest.raises(ShapeError, match="params has 2 entries for 1 agents"):
        Game(agents=(a,), horizon=3, dt=0.1, params=({}, {}))
    with pytest.raises(TypeError, match="torch.Tensor"):
        Game(agents=(a,), horizon=3, dt=0.1, params=({"w": [1.0]},))
    with pytest.raises(ShapeError, match="batch-first"):
        Game(agents=(a,), horizon=3, dt=0.1, params=({"w": torch.tensor(1.0)},))
    with pytest.raises(NonFiniteError, match="w"):
        Game(agents=(a,), horizon=3, dt=0.1, params=({"w": torch.tensor([math.inf])},))
    with pytest.raises(ShapeError, match="time-varying"):
        Game(agents=(a,), horizon=3, dt=0.1, params=({"reference": torch.zeros(1, 3, 4)},),
             time_varying=frozenset({"reference"}))
    # Shared (batch 1) and batched params mix; two different batches do not.
    ok = Game(agents=(a, a), horizon=3, dt=0.1,
              params=({"w": torch.zeros(1, 2)}, {"w": torch.zeros(4, 2)}))
    assert ok.batch_size == 4
    with pytest.raises(ShapeError, match="batch"):
        Game(agents=(a, a), horizon=3, dt=0.1,
             params=({"w": torch.zeros(3, 2)}, {"w": torch.zeros(4, 2)}))


def test_check_state():
    g = _hetero_game()
    assert g.check_state(torch.zeros(9, dtype=F64)).shape == (1, 9)
    with pytest.raises(ShapeError, match=r"state sizes \[2, 3, 4\]"):
        g.check_state(torch.zeros(1, 8, dtype=F64))
    with pytest.raises(TypeError):
        g.check_state([0.0] * 9)
    # A single x0 is shared by a batch of parameters.
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64)
    game = maxent_madg_game(x0.expand(3, -1))
    assert game.check_state(x0.unsqueeze(0)).shape == (3, 8)


def test_select_and_with_params():
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).expand(3, -1).clone()
    x0[:, 0] += torch.arange(3, dtype=F64)
    game = maxent_madg_game(x0, horizon=5)
    sub = game.select(torch.tensor([2, 0]))
    assert sub.batch_size == 2
    torch.testing.assert_close(sub.params[0]["reference"],
                               game.params[0]["reference"][torch.tensor([2, 0])])
    other = game.with_params(tuple({**p, "weights": 2 * p["weights"]} for p in game.params))
    torch.testing.assert_close(other.params[0]["weights"], 2 * game.params[0]["weights"])
    assert other.agents is game.agents


@pytest.mark.parametrize("N", [2, 3])
def test_maxent_madg_game(N):
    x0 = torch.tensor(MAXENT_MADG_X0[N], dtype=F64).unsqueeze(0)
    T = 7
    game = maxent_madg_game(x0, horizon=T)
    assert game.num_agents == N and game.horizon == T and game.dt == 0.1
    assert all(isinstance(a.dynamics, Unicycle) for a in game.agents)
    for i, a in enumerate(game.agents):
        assert isinstance(a.cost, FeatureCost) and a.cost.names == MAXENT_MADG_FEATURES
        torch.testing.assert_close(game.params[i]["weights"][0],
                                   torch.tensor(MAXENT_MADG_WEIGHTS[N][i], dtype=F64))
    # The default reference is the zero-control rollout (constant speed and heading).
    ref = torch.cat([game.params[i]["reference"] for i in range(N)], dim=-1)
    straight = game.rollout(x0, torch.zeros(1, T, 2 * N, dtype=F64))
    torch.testing.assert_close(ref, straight, rtol=1e-12, atol=1e-12)


def test_navigation_game():
    goals = torch.tensor([[[5.0, 0.0], [0.0, 5.0]]], dtype=F64).expand(2, -1, -1)
    w = torch.rand(2, 2, 3, dtype=F64)
    g = navigation_game(goals, w, horizon=4, dt=0.5)
    assert all(isinstance(a.dynamics, DoubleIntegrator) for a in g.agents)
    assert g.agents[0].cost.names == PAPER_FEATURES and g.batch_size == 2
    g2 = navigation_game(goals, w, horizon=4, dynamics="unicycle", control_effort=0.1)
    assert g2.agents[1].cost.names == (*PAPER_FEATURES, "control_effort")
    torch.testing.assert_close(g2.params[1]["weights"][:, :3], w[:, 1])
    assert bool((g2.params[1]["weights"][:, 3] == 0.1).all())
    with pytest.raises(ValueError, match="unknown dynamics"):
        navigation_game(goals, w, dynamics="bicycle")
