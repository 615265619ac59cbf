"""The learned cost and dynamics as madg game components, solved by solve_game."""

from __future__ import annotations

import pytest
import torch

from madg.game.costs import Cost
from madg.game.dynamics import Dynamics
from madg.learn.learned_cost import LearnedCost, ModelDynamics, learned_game
from madg.solve import SolverSettings, solve_game


def _setup(trained_run, B: int = 3):  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    model = res.model
    train = data.split_subset("train")
    slots = torch.arange(B * 2).reshape(B, 2)  # the first B training episodes' agents
    emb = model.embeddings(slots).detach()
    x0 = train.states[:B, 0].reshape(B, -1)
    return model, emb, x0


def test_learned_components_satisfy_the_protocols(trained_run) -> None:  # type: ignore[no-untyped-def]
    model, emb, x0 = _setup(trained_run)
    cost = LearnedCost(model, 0)
    dyn = ModelDynamics(model)
    assert isinstance(cost, Cost) and isinstance(dyn, Dynamics)
    t = torch.zeros(3, dtype=torch.float64)
    u = torch.randn(3, 4, dtype=torch.float64)
    c = cost(x0, u, t, {"embedding": emb[:, 0]})
    assert c.shape == (3,) and c.dtype == torch.float64 and torch.isfinite(c).all()
    assert torch.isfinite(cost(x0, None, t, {"embedding": emb[:, 0]})).all()
    none = LearnedCost(model, 0, terminal="none")
    assert (none(x0, None, t, {"embedding": emb[:, 0]}) == 0).all()
    # the cost is agent 0's own: the other agent's control does not enter it
    u2 = u.clone()
    u2[:, 2:] += 1.0
    torch.testing.assert_close(cost(x0, u2, t, {"embedding": emb[:, 0]}), c)
    nxt = dyn(x0[:, :4], u[:, :2])
    torch.testing.assert_close(nxt, model.step(x0[:, None, :4], u[:, None, :2])[:, 0])
    with pytest.raises(ValueError):
        LearnedCost(model, 2)


@pytest.mark.parametrize("dynamics", ["model", "known"])
def test_solve_game_with_the_learned_cost(trained_run, dynamics: str) -> None:  # type: ignore[no-untyped-def]
    model, emb, x0 = _setup(trained_run)
    game = learned_game(model, emb, horizon=6, dynamics=dynamics)
    sol = solve_game(game, x0, SolverSettings(max_iterations=30, tolerance=1e-3))
    for v in (sol.states, sol.controls, sol.covariances, sol.costs):
        assert torch.isfinite(v).all()
    assert not bool(sol.failed.any())
    assert bool(sol.converged.all())


def test_one_step_learned_game_gives_back_the_learned_ece_policy(trained_run) -> None:  # type: ignore[no-untyped-def]
    """With horizon 1 and no terminal cost each agent's equilibrium control minimises its
    learned cost at x0 and its ECE covariance is tau H^-1: exp(-C/tau) itself."""
    data, res, _ = trained_run
    model, emb, x0 = _setup(trained_run)
    tau = res.config.loss.entropy / res.config.loss.ece
    game = learned_game(model, emb, horizon=1, terminal="none")
    sol = solve_game(game, x0, SolverSettings(temperature=tau, tolerance=1e-6,
                                              max_iterations=50))
    assert bool(sol.converged.all())
    B, N, m = x0.shape[0], 2, 2
    xs = x0.reshape(B, N, 4)
    with torch.no_grad():
        ctx = model.cost_context(xs, emb)
        _, mu, P, _ = model.cost._quadratic(ctx)  # the quadratic form: argmin and precision
    u_star = model.denorm_control(mu)  # (B, N, m), physical
    torch.testing.assert_close(sol.controls[:, 0].reshape(B, N, m), u_star, rtol=1e-4, atol=1e-4)
    s = model.control_std
    cov = tau * torch.linalg.inv(P) * s.unsqueeze(-1) * s.unsqueeze(-2)
    for i in range(N):
        block = sol.covariances[:, 0, i * m : (i + 1) * m, i * m : (i + 1) * m]
        torch.testing.assert_close(block, cov[:, i], rtol=1e-3, atol=1e-6)
    # a different embedding is a different agent: another control
    other = learned_game(model, emb.flip(0), horizon=1, terminal="none")
    sol2 = solve_game(other, x0, SolverSettings(temperature=tau, tolerance=1e-6))
    assert (sol2.controls - sol.controls).abs().max() > 1e-3


def test_learned_cost_predictions_replan_one_step_games(trained_run) -> None:  # type: ignore[no-untyped-def]
    """The evaluation's "learned cost in the solver": each predicted step is the step of
    the one-step learned game solved at the previous predicted state."""
    from madg.errors import ShapeError
    from madg.evaluate.protocol import learned_cost_predictions

    data, res, _ = trained_run
    model = res.model
    train = data.split_subset("train").subset(torch.arange(3))
    slots = torch.arange(6).reshape(3, 2)
    emb = model.embeddings(slots).detach()
    k = 4
    pred = learned_cost_predictions(model, train, emb, k)
    T, N = train.horizon, train.num_agents
    assert pred.shape == (3, T - k, N, train.state_dim) and torch.isfinite(pred).all()
    game = learned_game(model, emb, horizon=1, terminal="none")
    settings = SolverSettings(temperature=0.0, tolerance=1e-4, max_iterations=50)
    x = train.states[:, k].reshape(3, -1).double()
    for s in range(2):
        sol = solve_game(game, x, settings)
        x = game.step(x, sol.controls[:, 0])
        torch.testing.assert_close(pred[:, s].reshape(3, -1), x, rtol=1e-6, atol=1e-6)
    with pytest.raises(ShapeError):
        learned_cost_predictions(model, train, emb[:2], k)
