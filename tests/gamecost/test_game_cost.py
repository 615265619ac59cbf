"""The learned N-agent stage cost: exact expansion, positive definite control Hessian,
permutation invariance, any N, and the solver on it."""

from __future__ import annotations

import pytest
import torch

from madg.errors import ShapeError
from madg.game.dynamics import DoubleIntegrator
from madg.learn.game_cost import GameCost, GameCostNet, GameCostSpec
from madg.learn.game_train import GameModel, GameTrainSettings
from madg.solve.derivatives import batched_gradient_hessian
from madg.solve.ilq import SolverSettings, solve_game


def _net(goal: bool = False, terminal: bool = False, scale: float = 1.0,
         anchored: bool = False) -> GameCostNet:
    net = GameCostNet(GameCostSpec(goal_conditioned=goal, terminal=terminal,
                                   anchored=anchored)).double()
    with torch.no_grad():
        for p in net.parameters():  # random, not the near-constant initialisation
            p.normal_(0.0, scale)
        if anchored:
            net.anchor_std.uniform_(0.5, 2.0)
        net.state_std.uniform_(0.5, 2.0)
        net.rel_std.uniform_(0.5, 2.0)
        net.control_std.uniform_(0.5, 2.0)
        net.state_mean.normal_()
    return net


@pytest.mark.parametrize("N", [1, 2, 3])
@pytest.mark.parametrize(("goal", "anchored"), [(False, False), (True, False), (False, True),
                                                (True, True)])
def test_expansion_matches_autodiff(N: int, goal: bool, anchored: bool) -> None:
    net = _net(goal=goal, terminal=True, anchored=anchored)
    S = 6
    x, u, e = torch.randn(S, N, 4), torch.randn(S, N, 2), torch.randn(S, N, 8)
    g = torch.randn(S, N, 2) if goal else None
    a = torch.randn(S, N, 4) if anchored else None
    ex = net.expansion(x, u, e, g, a)
    nx = 4 * N

    def f(z: torch.Tensor) -> torch.Tensor:
        return net.value(z[:, :nx].reshape(S, N, 4), z[:, nx:].reshape(S, N, 2), e, g, a)

    z = torch.cat([x.reshape(S, -1), u.reshape(S, -1)], -1)
    assert torch.allclose(f(z), ex.value, atol=1e-10)
    for i in range(N):
        grad, hess = batched_gradient_hessian(lambda w, i=i: f(w)[:, i], z)
        c = slice(nx + 2 * i, nx + 2 * i + 2)
        assert hess[:, :nx, :nx].abs().max() > 1e-3  # a real check, not zeros against zeros
        torch.testing.assert_close(ex.state_gradient[:, i], grad[:, :nx], rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(ex.state_hessian[:, i], hess[:, :nx, :nx], rtol=1e-8,
                                   atol=1e-10)
        torch.testing.assert_close(ex.control_gradient[:, i], grad[:, c])
        torch.testing.assert_close(ex.control_hessian[:, i], hess[:, c, c])
        assert hess[:, c, :nx].abs().max() == 0  # no control-state cross term
    # terminal cost
    end = net.expansion(x, None, e, g, a)
    xt = x.reshape(S, -1)
    grad, hess = batched_gradient_hessian(
        lambda w: net.value(w.reshape(S, N, 4), None, e, g, a)[:, 0], xt)
    torch.testing.assert_close(end.state_gradient[:, 0], grad)
    torch.testing.assert_close(end.state_hessian[:, 0], hess)


def test_a_wrong_hessian_fails_the_check() -> None:
    """Negative control of the comparison above: one layer's curvature dropped."""
    net = _net()
    S, N = 4, 2
    x, u, e = torch.randn(S, N, 4), torch.randn(S, N, 2), torch.randn(S, N, 8)
    ex = net.expansion(x, u, e)
    z = torch.cat([x.reshape(S, -1), u.reshape(S, -1)], -1)
    _, hess = batched_gradient_hessian(
        lambda w: net.value(w[:, :8].reshape(S, N, 4), w[:, 8:].reshape(S, N, 2), e)[:, 0], z)
    assert not torch.allclose(0.9 * ex.state_hessian[:, 0], hess[:, :8, :8], atol=1e-6)


def test_an_anchored_cost_depends_on_the_anchor_and_needs_one() -> None:
    """The anchored cost reads each agent's first state (moving it changes the cost);
    the plain cost has no such input, and the anchored one refuses to run without it."""
    S, N = 5, 2
    x, u, e = torch.randn(S, N, 4), torch.randn(S, N, 2), torch.randn(S, N, 8)
    a = torch.randn(S, N, 4)
    net = _net(anchored=True)
    moved = a + torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert (net.value(x, u, e, None, a) - net.value(x, u, e, None, moved)).abs().min() > 1e-6
    with pytest.raises(ShapeError, match="first states"):
        net.value(x, u, e)
    plain = _net()
    torch.testing.assert_close(plain.value(x, u, e, None, a), plain.value(x, u, e))
    # the game's agents read it from their params, each its own first state
    model = GameModel(cost=net.float(), dynamics=DoubleIntegrator(0.1),
                      dynamics_name="double_integrator", dt=0.1,
                      embeddings=torch.zeros(S, N, 8), settings=GameTrainSettings())
    with pytest.raises(ShapeError, match="first states"):
        model.game(e.float(), 5)
    game = model.game(e.float(), 5, anchors=a.float())
    assert torch.equal(game.params[1]["anchor"], a[:, 1].float().double())


@pytest.mark.parametrize("scale", [0.1, 1.0, 5.0])
def test_control_hessian_is_positive_definite_by_construction(scale: float) -> None:
    net = _net(scale=scale)
    for _ in range(5):
        e = 3.0 * torch.randn(200, 8)
        ev = torch.linalg.eigvalsh(net.control_matrix(e))
        assert bool((ev >= net.spec.control_floor * (1 - 1e-9)).all())
    x, u, e = torch.randn(50, 3, 4), torch.randn(50, 3, 2), torch.randn(50, 3, 8)
    R = net.expansion(x, u, e).control_hessian
    assert bool((torch.linalg.eigvalsh(R) > 0).all())


@pytest.mark.parametrize("N", [2, 3, 4])
def test_cost_is_invariant_to_the_order_of_the_others(N: int) -> None:
    net = _net()
    S = 5
    x, u, e = torch.randn(S, N, 4), torch.randn(S, N, 2), torch.randn(S, N, 8)
    c = net.value(x, u, e)
    perm = torch.randperm(N)
    cp = net.value(x[:, perm], u[:, perm], e[:, perm])
    torch.testing.assert_close(cp, c[:, perm])  # permuting agents permutes their costs
    # agent 0's cost with the others shuffled (its own row fixed)
    others = torch.randperm(N - 1) + 1
    order = torch.cat([torch.zeros(1, dtype=torch.long), others])
    torch.testing.assert_close(net.value(x[:, order], u[:, order], e[:, order])[:, 0], c[:, 0])
    # negative control: moving another agent changes agent 0's cost
    x2 = x.clone()
    x2[:, 1, :2] += 0.5
    assert not torch.allclose(net.value(x2, u, e)[:, 0], c[:, 0])


def test_game_cost_quadratize_matches_autodiff() -> None:
    net = _net()
    N, S = 3, 7
    cost = GameCost(net, 1, N)
    z = torch.randn(S, 4 * N + 2 * N)
    params = {"embedding": torch.randn(S, 8)}
    t = torch.zeros(S)
    g, h = cost.quadratize(z[:, :12], z[:, 12:], t, params)
    g2, h2 = batched_gradient_hessian(lambda w: cost(w[:, :12], w[:, 12:], t, params), z)
    torch.testing.assert_close(g, g2)
    torch.testing.assert_close(h, h2)


@pytest.mark.parametrize("N", [2, 3])
def test_solve_game_converges_on_the_learned_game(N: int) -> None:
    net = GameCostNet(GameCostSpec())
    model = GameModel(cost=net, dynamics=DoubleIntegrator(0.1), dynamics_name="double_integrator",
                      dt=0.1, embeddings=torch.randn(2, N, 8), settings=GameTrainSettings())
    game = model.game(torch.randn(4, N, 8), 15)
    x0 = torch.randn(4, 4 * N, dtype=torch.float64)
    sol = solve_game(game, x0, SolverSettings(max_iterations=40))
    assert bool(sol.converged.all()) and bool(torch.isfinite(sol.states).all())
    assert sol.residual.max() < 1e-3
