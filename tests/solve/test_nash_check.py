"""Local feedback-Nash check (as in ilqgames): no agent lowers its own cost by perturbing
its feedforward terms while every agent keeps its feedback gains, and a deliberately
wrong strategy fails the same check.

Costs are those of the deterministic closed-loop rollout (temperature 0, the ECE mean).
Perturbations are +-eps d for random directions d of one agent's controls over the whole
horizon, so at a strategy that is not a local equilibrium one of each pair lowers that
agent's cost at first order.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import Tensor

from madg.game.library import MAXENT_MADG_X0, maxent_madg_game, navigation_game
from madg.solve import SolverSettings, solve_game, solve_lq_game
from madg.solve.lq import LQGame

EPS = 1e-3
DIRECTIONS = 24


def nash_violation(
    costs_of: Callable[[Tensor], Tensor],
    control_slices: list[slice],
    T: int,
    M: int,
    seed: int = 0,
) -> float:
    """max over agents i of (J_i(0) - min_d J_i(+-eps d)) / (1 + |J_i(0)|), where J_i(delta)
    is agent i's cost with its controls shifted by delta (K, T, M) (others' zero).
    costs_of(delta (K, T, M)) -> (K, N). Positive: some agent gains by deviating."""
    gen = torch.Generator().manual_seed(seed)
    base = costs_of(torch.zeros(1, T, M, dtype=torch.float64))[0]
    worst = -math.inf
    for i, sl in enumerate(control_slices):
        d = torch.randn(DIRECTIONS, T, sl.stop - sl.start, generator=gen, dtype=torch.float64)
        d = d / d.flatten(1).norm(dim=1).view(-1, 1, 1)
        delta = torch.zeros(2 * DIRECTIONS, T, M, dtype=torch.float64)
        delta[:DIRECTIONS, :, sl] = EPS * d
        delta[DIRECTIONS:, :, sl] = -EPS * d
        J = costs_of(delta)[:, i]
        worst = max(worst, float((base[i] - J.min()) / (1.0 + base[i].abs())))
    return worst


# ---- LQ games -------------------------------------------------------------------------


def lq_closed_loop_costs(lq: LQGame, x0: Tensor, P: Tensor, a: Tensor) -> Callable:
    """Costs (K, N) of the rollout u_t = -P_t x_t - a_t - delta_t of one LQ game (batch 1),
    written out from the game matrices (independent of the solver)."""

    def costs(delta: Tensor) -> Tensor:
        K = delta.shape[0]
        x = x0.expand(K, -1)
        N = lq.num_agents
        total = x.new_zeros(K, N)
        for t in range(lq.horizon):
            u = -x @ P[t].T - a[t] - delta[:, t]
            for i in range(N):
                Q, R, l = lq.Q[0, t, i], lq.R[0, t, i], lq.l[0, t, i]
                c = 0.5 * ((x @ Q) * x).sum(-1) + x @ l + 0.5 * ((u @ R) * u).sum(-1)
                if lq.H is not None:
                    c = c + ((u @ lq.H[0, t, i]) * x).sum(-1) + u @ lq.r[0, t, i]
                total[:, i] += c
            x = x @ lq.A[0, t].T + u @ lq.B[0, t].T
        for i in range(N):
            total[:, i] += 0.5 * ((x @ lq.Q_T[0, i]) * x).sum(-1) + x @ lq.l_T[0, i]
        return total

    return costs


def random_lq_with_linear_terms(make_lq, random_lq, seed, dims, n, T):
    rng = np.random.default_rng(seed)
    prob = random_lq(rng, n, dims, coupling=0.1, spectral_radius=1.0)
    N, M = len(dims), sum(dims)
    return make_lq(
        prob["A"], prob["B"], prob["Q"], prob["R"], prob["Q"], dims, horizon=T,
        l=rng.standard_normal((N, n)), l_T=rng.standard_normal((N, n)),
        H=0.1 * rng.standard_normal((N, M, n)), r=rng.standard_normal((N, M)),
    )


def _slices(dims):
    s = np.cumsum([0, *dims])
    return [slice(int(s[i]), int(s[i + 1])) for i in range(len(dims))]


@pytest.mark.parametrize("dims,n,seed", [((1, 1), 3, 0), ((2, 1), 4, 1), ((1, 2, 1), 4, 2)])
def test_lq_nash_passes_and_wrong_strategies_fail(make_lq, random_lq, dims, n, seed):
    T = 8
    lq = random_lq_with_linear_terms(make_lq, random_lq, seed, dims, n, T)
    sol = solve_lq_game(lq, temperature=0.0)
    x0 = torch.linspace(-1.0, 1.0, n, dtype=torch.float64).unsqueeze(0)
    P, a = sol.P[0], sol.a[0]
    slices, M = _slices(dims), sum(dims)
    assert nash_violation(lq_closed_loop_costs(lq, x0, P, a), slices, T, M) < 1e-10

    # Negative controls: wrong offsets, wrong gains.
    a_bad = a.clone()
    a_bad[:, slices[0]] += 0.05
    assert nash_violation(lq_closed_loop_costs(lq, x0, P, a_bad), slices, T, M) > 1e-6
    P_bad = P + 0.05 * torch.randn(P.shape, generator=torch.Generator().manual_seed(1),
                                   dtype=torch.float64)
    assert nash_violation(lq_closed_loop_costs(lq, x0, P_bad, a), slices, T, M) > 1e-6


# ---- nonlinear games ------------------------------------------------------------------


def _params_at(game, i: int, t: int) -> dict[str, Tensor]:
    """Agent i's parameters at step t (time-varying ones sliced)."""
    return {k: (v[:, t] if k in game.time_varying else v) for k, v in game.params[i].items()}


def game_closed_loop_costs(game, x0: Tensor, gains: Tensor, offsets: Tensor) -> Callable:
    """Costs (K, N) of the rollout u_t = -gains_t x_t - offsets_t - delta_t through the
    game's true dynamics and costs (not the solver's approximations); batch-1 game."""

    def costs(delta: Tensor) -> Tensor:
        K = delta.shape[0]
        x = x0.expand(K, -1)
        N = game.num_agents
        total = x.new_zeros(K, N)
        for t in range(game.horizon):
            u = -x @ gains[t].T - offsets[t] - delta[:, t]
            tt = torch.full((K,), float(t), dtype=x.dtype)
            for i, agent in enumerate(game.agents):
                total[:, i] += agent.cost(x, u, tt, _params_at(game, i, t))
            x = game.step(x, u)
        tt = torch.full((K,), float(game.horizon), dtype=x.dtype)
        for i, agent in enumerate(game.agents):
            total[:, i] += agent.cost(x, None, tt, _params_at(game, i, game.horizon))
        return total

    return costs


def _nonlinear_cases():
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=torch.float64).unsqueeze(0)
    yield "maxent_madg", maxent_madg_game(x0, horizon=15), x0
    goals = torch.tensor([[[5.0, 0.0], [0.0, 5.0]]], dtype=torch.float64)
    w = torch.tensor([[[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]], dtype=torch.float64)
    x0 = torch.tensor([[-5.0, 0.0, 0.0, 0.0, 0.0, -5.0, 0.0, 0.0]], dtype=torch.float64)
    yield "navigation", navigation_game(goals, w, horizon=10, dt=0.5, control_effort=0.5), x0


@pytest.mark.parametrize("case", list(_nonlinear_cases()), ids=lambda c: c[0])
def test_nonlinear_equilibrium_passes_and_wrong_strategy_fails(case):
    _, game, x0 = case
    settings = SolverSettings(temperature=0.0, tolerance=1e-10, max_iterations=100)
    sol = solve_game(game, x0, settings)
    assert bool(sol.converged.all()) and not bool(sol.failed.any())
    T, M = game.horizon, game.control_dim
    slices = list(game.control_slices)
    gains, offsets = sol.gains[0], sol.offsets[0]
    costs = game_closed_loop_costs(game, x0, gains, offsets)
    # The unperturbed closed loop reproduces the solver's nominal costs.
    torch.testing.assert_close(costs(torch.zeros(1, T, M, dtype=torch.float64)), sol.costs,
                               rtol=1e-10, atol=1e-10)
    assert nash_violation(costs, slices, T, M) < 1e-9

    off_bad = offsets.clone()
    off_bad[:, slices[0]] += 0.05
    assert nash_violation(game_closed_loop_costs(game, x0, gains, off_bad), slices, T, M) > 1e-6
    g_bad = gains + 0.02 * torch.randn(gains.shape, generator=torch.Generator().manual_seed(2),
                                       dtype=torch.float64)
    assert nash_violation(game_closed_loop_costs(game, x0, g_bad, offsets), slices, T, M) > 1e-6
