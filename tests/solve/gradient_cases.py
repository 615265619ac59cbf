"""Shared cases of the gradient tests (test_implicit, test_adjoint_krylov,
test_likelihood): the converged solver's settings, a random linear functional of a
solution, directional checks against central differences, the two-agent crossing of
double integrators and a two-agent game with nn.Module costs."""

from __future__ import annotations

from collections.abc import Callable

import torch

from madg.game import Agent, DoubleIntegrator, Game
from madg.game.library import navigation_game
from madg.solve import SolverSettings

TIGHT = SolverSettings(tolerance=1e-10, max_iterations=200, control_regularization=1e-9)


def loss(sol, cx, cu):
    """A linear functional of the states and controls, plus the costs."""
    return (sol.states * cx).sum() + (sol.controls * cu).sum() + sol.costs.sum()


def random_weights(sol):
    """The functional's weights (cx, cu), the same for every call."""
    torch.manual_seed(7)
    return (torch.randn_like(sol.states), torch.randn_like(sol.controls))


def check_directional(f, theta, direction, h=1e-5, rtol=1e-4):
    """Directional derivative of f at theta: autograd against central differences."""
    th = theta.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(th), th)
    auto = float((g * direction).sum())
    with torch.no_grad():
        fd = float((f(theta + h * direction) - f(theta - h * direction)) / (2 * h))
    assert abs(auto - fd) <= rtol * max(abs(fd), 1e-3), (auto, fd)
    return auto, fd


def central_difference_in_place(param: torch.Tensor, direction: torch.Tensor,
                                f: Callable[[], torch.Tensor], h: float = 1e-5) -> float:
    """(f(p + h d) - f(p - h d)) / 2h, moving the tensor ``param`` itself (a module's
    parameter, a cost's own tensor) and restoring it."""
    with torch.no_grad():
        param += h * direction
        up = f()
        param -= 2 * h * direction
        dn = f()
        param += h * direction
    return float((up - dn) / (2 * h))


def crossing(b=2, T=25):
    """Two double integrators crossing (the crossing scenario's costs): goals, weights,
    x0, T."""
    goals = torch.tensor([[[2.0, 0.2], [0.1, 2.0]]], dtype=torch.float64).repeat(b, 1, 1)
    w = torch.tensor([[[1.0, 0.4, 0.5], [1.2, 0.3, 0.4]]], dtype=torch.float64).repeat(b, 1, 1)
    x0 = torch.tensor([[-2.0, 0.0, 1.0, 0.0, 0.0, -2.0, 0.0, 1.0]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x0 = x0 + 0.1 * torch.randn(b, 8, generator=g, dtype=torch.float64)
    goals = goals + 0.2 * torch.randn(b, 2, 2, generator=g, dtype=torch.float64)
    return goals, w, x0, T


def nav(goals, w, T):
    return navigation_game(goals, w, horizon=T, control_effort=0.5)


class MLPCost(torch.nn.Module):
    """A smooth learned cost of agent i's state and control."""

    def __init__(self, xs: slice, us: slice) -> None:
        super().__init__()
        self.xs, self.us = xs, us
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(),
                                       torch.nn.Linear(8, 1)).double()

    def forward(self, x, u, t, params):
        c = self.net(x[:, self.xs]).squeeze(-1) + 0.1 * (x[:, self.xs] ** 2).sum(-1)
        if u is not None:
            c = c + 0.5 * (u[:, self.us] ** 2).sum(-1)
        return c


def mlp_cost_game(seed: int, batch: int, horizon: int = 10):
    """Two double integrators with :class:`MLPCost` costs (drawn from ``seed``) and
    ``batch`` random starts: (game, costs, x0)."""
    torch.manual_seed(seed)
    dyn = DoubleIntegrator(0.1)
    costs = (MLPCost(slice(0, 4), slice(0, 2)), MLPCost(slice(4, 8), slice(2, 4)))
    game = Game(agents=tuple(Agent(dyn, c) for c in costs), horizon=horizon, dt=0.1)
    x0 = torch.randn(batch, 8, dtype=torch.float64)
    return game, costs, x0
