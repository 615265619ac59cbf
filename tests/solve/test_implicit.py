"""Gradients of solve_game solutions (implicit differentiation of the iLQ fixed point)
against central finite differences of the converged solver (tolerance 1e-10), against
unrolled autograd, and the one-step approximation as a negative control."""

from __future__ import annotations

import pytest
import torch
from gradient_cases import (
    TIGHT,
    central_difference_in_place,
    check_directional,
    crossing,
    loss,
    mlp_cost_game,
    nav,
    random_weights,
)
from test_likelihood import lq_game

from madg.solve import solve_game
from madg.solve.implicit import AdjointSettings, ilq_map, solve_game_differentiable


def test_lq_game_gradients_are_exact_in_x0_and_cost_tensors(rng):
    game, _, _, mats = lq_game(rng, (2, 3), (1, 2), horizon=6)
    x0 = torch.as_tensor(rng.standard_normal((3, game.state_dim)))
    with torch.no_grad():
        cx, cu = random_weights(solve_game(game, x0, TIGHT))

    def f_x0(x):
        return loss(solve_game(game, x, TIGHT), cx, cu)

    check_directional(f_x0, x0, torch.randn_like(x0))
    q = mats[1]["q"]
    d = torch.randn_like(q)
    # Through the cost's own tensor: autograd wrt q itself, FD by perturbing it.
    q.requires_grad_(True)
    (g,) = torch.autograd.grad(loss(solve_game(game, x0, TIGHT), cx, cu), q)
    fd = central_difference_in_place(q, d, lambda: loss(solve_game(game, x0, TIGHT), cx, cu))
    assert abs(float((g * d).sum()) - fd) <= 1e-4 * max(abs(fd), 1e-3)


@pytest.mark.parametrize("wrt", ["goals", "weights", "x0"])
def test_crossing_gradients_match_finite_differences(wrt):
    goals, w, x0, T = crossing()
    with torch.no_grad():
        sol = solve_game(nav(goals, w, T), x0, TIGHT)
    assert bool(sol.converged.all())
    cx, cu = random_weights(sol)

    def f(theta):
        args = {"goals": goals, "weights": w, "x0": x0}
        args[wrt] = theta
        s = solve_game(nav(args["goals"], args["weights"], T), args["x0"], TIGHT)
        return loss(s, cx, cu)

    theta = {"goals": goals, "weights": w, "x0": x0}[wrt]
    torch.manual_seed(1)
    check_directional(f, theta, torch.randn_like(theta))


def test_nn_module_cost_gradient_matches_finite_differences():
    game, costs, x0 = mlp_cost_game(3, 2)
    p = costs[0].net[0].weight
    with torch.no_grad():
        cx, cu = random_weights(solve_game(game, x0, TIGHT))
    (g,) = torch.autograd.grad(loss(solve_game(game, x0, TIGHT), cx, cu), p)
    d = torch.randn_like(p)
    fd = central_difference_in_place(p, d, lambda: loss(solve_game(game, x0, TIGHT), cx, cu))
    assert abs(float((g * d).sum()) - fd) <= 1e-4 * max(abs(fd), 1e-3)


def test_matches_unrolled_autograd_and_beats_one_step():
    goals, w, x0, T = crossing(b=2, T=12)
    goals = goals.clone().requires_grad_(True)
    game = nav(goals, w, T)
    sol = solve_game(game, x0, TIGHT)
    cx, cu = random_weights(sol)
    (g_impl,) = torch.autograd.grad(loss(sol, cx, cu), goals)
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
    (g_one,) = torch.autograd.grad(loss(sol1, cx, cu), goals)
    err_one = float((g_one - g_unr).norm() / g_unr.norm())
    err_impl = float((g_impl - g_unr).norm() / g_unr.norm())
    assert err_impl < 0.01 * err_one  # the adjoint removes the one-step error


def test_no_gradient_inputs_keep_the_plain_solver():
    goals, w, x0, T = crossing(b=2, T=10)
    sol = solve_game(nav(goals, w, T), x0, TIGHT)
    assert not sol.states.requires_grad
    sol_g = solve_game(nav(goals, w.clone().requires_grad_(True), T), x0, TIGHT)
    assert sol_g.states.requires_grad
    torch.testing.assert_close(sol_g.states.detach(), sol.states, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(sol_g.gains.detach(), sol.gains, rtol=1e-6, atol=1e-8)
