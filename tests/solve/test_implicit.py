"""Gradients of solve_game solutions (implicit differentiation of the iLQ fixed point)
against central finite differences of the converged solver (tolerance 1e-10), against
unrolled autograd, and the one-step approximation as a negative control."""

from __future__ import annotations

import pytest
import torch
from test_likelihood import MLPCost, lq_game

from madg.game import Agent, DoubleIntegrator, Game
from madg.game.library import navigation_game
from madg.solve import SolverSettings, solve_game
from madg.solve.implicit import AdjointSettings, ilq_map, solve_game_differentiable

TIGHT = SolverSettings(tolerance=1e-10, max_iterations=200, control_regularization=1e-9)


def _loss(sol, cx, cu):
    return (sol.states * cx).sum() + (sol.controls * cu).sum() + sol.costs.sum()


def _check(f, theta, direction, h=1e-5, rtol=1e-4):
    """Directional derivative of f at theta: autograd against central differences."""
    th = theta.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(th), th)
    auto = float((g * direction).sum())
    with torch.no_grad():
        fd = float((f(theta + h * direction) - f(theta - h * direction)) / (2 * h))
    assert abs(auto - fd) <= rtol * max(abs(fd), 1e-3), (auto, fd)
    return auto, fd


def _weights(sol):
    torch.manual_seed(7)
    return (torch.randn_like(sol.states), torch.randn_like(sol.controls))


def test_lq_game_gradients_are_exact_in_x0_and_cost_tensors(rng):
    game, _, _, mats = lq_game(rng, (2, 3), (1, 2), horizon=6)
    x0 = torch.as_tensor(rng.standard_normal((3, game.state_dim)))
    with torch.no_grad():
        cx, cu = _weights(solve_game(game, x0, TIGHT))

    def f_x0(x):
        return _loss(solve_game(game, x, TIGHT), cx, cu)

    _check(f_x0, x0, torch.randn_like(x0))
    q = mats[1]["q"]
    d = torch.randn_like(q)
    # Through the cost's own tensor: autograd wrt q itself, FD by perturbing it.
    q.requires_grad_(True)
    (g,) = torch.autograd.grad(_loss(solve_game(game, x0, TIGHT), cx, cu), q)
    h = 1e-5
    with torch.no_grad():
        q += h * d
        up = _loss(solve_game(game, x0, TIGHT), cx, cu)
        q -= 2 * h * d
        dn = _loss(solve_game(game, x0, TIGHT), cx, cu)
        q += h * d
    fd = float((up - dn) / (2 * h))
    assert abs(float((g * d).sum()) - fd) <= 1e-4 * max(abs(fd), 1e-3)


def _crossing(b=2, T=25):
    """Two double integrators crossing (the crossing scenario's costs)."""
    goals = torch.tensor([[[2.0, 0.2], [0.1, 2.0]]], dtype=torch.float64).repeat(b, 1, 1)
    w = torch.tensor([[[1.0, 0.4, 0.5], [1.2, 0.3, 0.4]]], dtype=torch.float64).repeat(b, 1, 1)
    x0 = torch.tensor([[-2.0, 0.0, 1.0, 0.0, 0.0, -2.0, 0.0, 1.0]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x0 = x0 + 0.1 * torch.randn(b, 8, generator=g, dtype=torch.float64)
    goals = goals + 0.2 * torch.randn(b, 2, 2, generator=g, dtype=torch.float64)
    return goals, w, x0, T


def _nav(goals, w, T):
    return navigation_game(goals, w, horizon=T, control_effort=0.5)


@pytest.mark.parametrize("wrt", ["goals", "weights", "x0"])
def test_crossing_gradients_match_finite_differences(wrt):
    goals, w, x0, T = _crossing()
    with torch.no_grad():
        sol = solve_game(_nav(goals, w, T), x0, TIGHT)
    assert bool(sol.converged.all())
    cx, cu = _weights(sol)

    def f(theta):
        args = {"goals": goals, "weights": w, "x0": x0}
        args[wrt] = theta
        s = solve_game(_nav(args["goals"], args["weights"], T), args["x0"], TIGHT)
        return _loss(s, cx, cu)

    theta = {"goals": goals, "weights": w, "x0": x0}[wrt]
    torch.manual_seed(1)
    _check(f, theta, torch.randn_like(theta))


def test_nn_module_cost_gradient_matches_finite_differences():
    torch.manual_seed(3)
    dyn = DoubleIntegrator(0.1)
    costs = (MLPCost(slice(0, 4), slice(0, 2)), MLPCost(slice(4, 8), slice(2, 4)))
    game = Game(agents=tuple(Agent(dyn, c) for c in costs), horizon=10, dt=0.1)
    x0 = torch.randn(2, 8, dtype=torch.float64)
    p = costs[0].net[0].weight
    with torch.no_grad():
        cx, cu = _weights(solve_game(game, x0, TIGHT))
    (g,) = torch.autograd.grad(_loss(solve_game(game, x0, TIGHT), cx, cu), p)
    d = torch.randn_like(p)
    h = 1e-5
    with torch.no_grad():
        p += h * d
        up = _loss(solve_game(game, x0, TIGHT), cx, cu)
        p -= 2 * h * d
        dn = _loss(solve_game(game, x0, TIGHT), cx, cu)
        p += h * d
    fd = float((up - dn) / (2 * h))
    assert abs(float((g * d).sum()) - fd) <= 1e-4 * max(abs(fd), 1e-3)


def test_matches_unrolled_autograd_and_beats_one_step():
    goals, w, x0, T = _crossing(b=2, T=12)
    goals = goals.clone().requires_grad_(True)
    game = _nav(goals, w, T)
    sol = solve_game(game, x0, TIGHT)
    cx, cu = _weights(sol)
    (g_impl,) = torch.autograd.grad(_loss(sol, cx, cu), goals)
    # Unrolled: iterate the full iLQ step F in autograd from the zero-control rollout.
    u = torch.zeros(2, T, 4, dtype=torch.float64)
    x = game.rollout(x0, u)
    for _ in range(40):
        x, u, _ = ilq_map(game, x0, x, u, TIGHT)
    from madg.solve import total_costs

    unrolled = (x * cx).sum() + (u * cu).sum() + total_costs(game, x, u).sum()
    (g_unr,) = torch.autograd.grad(unrolled, goals)
    torch.testing.assert_close(g_impl, g_unr, rtol=1e-7, atol=1e-10)
    # One-step differentiation (no adjoint) is only approximate on a nonlinear game.
    sol1 = solve_game_differentiable(game, x0, TIGHT, adjoint=AdjointSettings(iterations=0))
    (g_one,) = torch.autograd.grad(_loss(sol1, cx, cu), goals)
    err_one = float((g_one - g_unr).norm() / g_unr.norm())
    err_impl = float((g_impl - g_unr).norm() / g_unr.norm())
    assert err_impl < 0.01 * err_one  # the adjoint removes the one-step error


def test_no_gradient_inputs_keep_the_plain_solver():
    goals, w, x0, T = _crossing(b=2, T=10)
    sol = solve_game(_nav(goals, w, T), x0, TIGHT)
    assert not sol.states.requires_grad
    sol_g = solve_game(_nav(goals, w.clone().requires_grad_(True), T), x0, TIGHT)
    assert sol_g.states.requires_grad
    torch.testing.assert_close(sol_g.states.detach(), sol.states, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(sol_g.gains.detach(), sol.gains, rtol=1e-6, atol=1e-8)
