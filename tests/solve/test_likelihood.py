"""The equilibrium likelihood of demonstrations: the exact Gaussian log-density on LQ games,
a score that vanishes in expectation at the true parameters, finite differences in cost
weights (feature costs, a quadratic cost's matrices, an nn.Module cost)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from gradient_cases import mlp_cost_game

from madg.errors import MadgError
from madg.game import Agent, FeatureCost, Game, LinearDynamics, QuadraticCost
from madg.game.library import navigation_game
from madg.solve import SolverSettings, simulate, solve_game, solve_lq_game
from madg.solve.likelihood import demonstration_controls, equilibrium_log_likelihood
from madg.solve.lq import LQGame

TIGHT = SolverSettings(control_regularization=1e-13, tolerance=1e-10, max_iterations=100)


def _t(a):
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def lq_game(rng, state_dims=(2, 2), control_dims=(1, 1), horizon=6, requires_grad=False):
    """A random LQ game as a madg Game (LinearDynamics, QuadraticCost) and its matrices."""
    n, M, N = sum(state_dims), sum(control_dims), len(state_dims)
    As = [np.eye(k) + 0.3 * rng.standard_normal((k, k)) for k in state_dims]
    Bs = [rng.standard_normal((k, m)) for k, m in zip(state_dims, control_dims, strict=True)]
    cs = np.cumsum([0, *control_dims])
    agents, mats = [], []
    for i in range(N):
        X = rng.standard_normal((n, n))
        Q = X @ X.T / n + 0.1 * np.eye(n)
        Y = 0.1 * rng.standard_normal((M, M))
        R = Y + Y.T
        W = rng.standard_normal((control_dims[i], control_dims[i]))
        R[cs[i] : cs[i + 1], cs[i] : cs[i + 1]] = W @ W.T + np.eye(control_dims[i])
        H = 0.1 * rng.standard_normal((M, n))
        q, r = rng.standard_normal(n), rng.standard_normal(M)
        ts = {k: _t(v).clone().requires_grad_(requires_grad) for k, v in
              dict(Q=Q, R=R, q=q, H=H, r=r, Q_T=2 * Q, q_T=q).items()}
        mats.append(ts)
        agents.append(Agent(LinearDynamics(_t(As[i]), _t(Bs[i])), QuadraticCost(**ts)))
    game = Game(agents=tuple(agents), horizon=horizon, dt=0.1)
    A, B = _t(scipy.linalg.block_diag(*As)), _t(scipy.linalg.block_diag(*Bs))
    return game, A, B, mats


def direct_lq(game_mats, A, B, control_dims, T, b):
    """The same LQ game in matrix form (absolute coordinates), batch b."""
    def st(k):
        return torch.stack([m[k].detach() for m in game_mats])

    def tile(v, extra=1):
        return v.expand(b, T, *v.shape).clone() if extra else v.expand(b, *v.shape).clone()

    return LQGame(A=tile(A), B=tile(B), Q=tile(st("Q")), l=tile(st("q")), R=tile(st("R")),
                  H=tile(st("H")), r=tile(st("r")), Q_T=tile(st("Q_T"), 0),
                  l_T=tile(st("q_T"), 0), control_dims=control_dims)


@pytest.mark.parametrize("dims", [((2, 2), (1, 1)), ((2, 3, 1), (1, 2, 1))])
def test_lq_game_likelihood_is_the_exact_gaussian_density(rng, dims):
    game, A, B, mats = lq_game(rng, *dims)
    T, b, tau = game.horizon, 3, 0.7
    # Arbitrary demonstrations (not equilibria): the density is exact anyway.
    x0 = _t(rng.standard_normal((b, game.state_dim)))
    u = _t(rng.standard_normal((b, T, game.control_dim)))
    x = game.rollout(x0, u)
    lik = equilibrium_log_likelihood(game, x, u, temperature=tau, settings=TIGHT)
    assert bool(lik.ok.all())
    ref = solve_lq_game(direct_lq(mats, A, B, game.control_dims, T, b), temperature=tau)
    for i, us in enumerate(game.control_slices):
        mean = -(ref.P[:, :, us] @ x[:, :T].unsqueeze(-1)).squeeze(-1) - ref.a[:, :, us]
        cov = ref.covariance[:, :, us, us]
        dist = torch.distributions.MultivariateNormal(mean, covariance_matrix=cov)
        torch.testing.assert_close(lik.log_prob[..., i], dist.log_prob(u[:, :, us]),
                                   rtol=1e-8, atol=1e-8)
    # The ECE mean controls and the deviation of the data from them.
    mean_all = -(ref.P @ x[:, :T].unsqueeze(-1)).squeeze(-1) - ref.a
    torch.testing.assert_close(lik.mean_controls, mean_all, rtol=1e-8, atol=1e-8)
    # Negative control: the same data under another temperature is a different density.
    other = equilibrium_log_likelihood(game, x, u, temperature=2 * tau, settings=TIGHT)
    assert not torch.allclose(other.log_prob, lik.log_prob, atol=1e-3)


def test_mean_path_has_zero_offsets_and_goal_score(rng):
    """On the ECE mean path a = 0, so the score of every linear cost term (which moves a
    but not the precisions) vanishes; the precisions' log-det still has a score."""
    game, A, B, mats = lq_game(rng, requires_grad=True)
    x0 = _t(rng.standard_normal((2, game.state_dim)))
    with torch.no_grad():
        sol = solve_game(game, x0, TIGHT)
    lik = equilibrium_log_likelihood(game, sol.states, sol.controls, temperature=0.5,
                                     settings=TIGHT)
    assert float(lik.offsets.detach().abs().max()) < 1e-9
    g = torch.autograd.grad(lik.per_game.sum(), [mats[0]["q"], mats[0]["r"], mats[0]["Q"]])
    assert float(g[0].abs().max()) < 1e-8 and float(g[1].abs().max()) < 1e-8
    assert float(g[2].abs().max()) > 1e-3  # the log-det term depends on Q


def test_score_vanishes_in_expectation_at_the_truth(rng):
    """Samples of the ECE policy: the mean score at the true parameters is O(1/sqrt(S))
    (Fisher's identity; exact density on an LQ game) and far larger at wrong ones."""
    game, A, B, mats = lq_game(rng, requires_grad=True)
    S, tau = 4000, 0.5
    settings = SolverSettings(temperature=tau, control_regularization=1e-13, tolerance=1e-10)
    x0 = _t(rng.standard_normal((1, game.state_dim))).expand(S, -1)
    with torch.no_grad():
        sol = solve_game(game, x0, settings)
        roll = simulate(game, sol, generator=torch.Generator().manual_seed(0))
    params = [mats[0]["q"], mats[0]["Q"], mats[1]["R"]]

    def mean_score(game):
        lik = equilibrium_log_likelihood(game, roll.states, roll.controls, settings=settings)
        return torch.autograd.grad(lik.per_game.mean(), params)

    at_truth = torch.cat([g.flatten() for g in mean_score(game)])
    # Per-sample scores have O(1) spread; their mean over S samples ~ 1/sqrt(S).
    assert float(at_truth.abs().max()) < 8.0 / math.sqrt(S)
    with torch.no_grad():
        mats[0]["q"] += 2.0
    wrong = torch.cat([g.flatten() for g in mean_score(game)])
    with torch.no_grad():
        mats[0]["q"] -= 2.0
    assert float(wrong.norm()) > 10 * float(at_truth.norm())


def _navigation(b=3, T=12):
    goals = torch.tensor([[[2.0, 0.3], [0.2, 2.0]]], dtype=torch.float64).expand(b, -1, -1)
    w = torch.tensor([[[1.0, 0.3, 0.5], [1.2, 0.2, 0.4]]], dtype=torch.float64).expand(b, -1, -1)
    game = navigation_game(goals.clone(), w.clone(), horizon=T, control_effort=0.5)
    x0 = torch.tensor([[-1.0, 0.0, 0.8, 0.0, 0.0, -1.0, 0.0, 0.8]], dtype=torch.float64)
    x0 = x0 + 0.1 * torch.randn(b, 8, dtype=torch.float64)
    return game, x0


def _with(game, i, name, value):
    params = [dict(p) for p in game.params]
    params[i][name] = value
    return game.with_params(params)


@pytest.mark.parametrize("name", ["weights", "goal"])
def test_finite_differences_in_feature_cost_parameters(name):
    game, x0 = _navigation()
    with torch.no_grad():
        sol = solve_game(game, x0, SolverSettings(tolerance=1e-8))
        roll = simulate(game, sol, generator=torch.Generator().manual_seed(1))
    theta = game.params[1][name].clone().requires_grad_(True)

    def f(th):
        g = _with(game, 1, name, th)
        return equilibrium_log_likelihood(g, roll.states, roll.controls).per_game.sum()

    (grad,) = torch.autograd.grad(f(theta), theta)
    h = 1e-6
    for k in range(theta.shape[-1]):
        e = torch.zeros_like(theta)
        e[:, k] = h
        with torch.no_grad():
            fd = (f(theta + e) - f(theta - e)) / (2 * h)
        assert abs(float(grad[:, k].sum()) - float(fd)) <= 1e-4 * (1 + abs(float(fd)))


def test_nn_module_cost_gradient_matches_finite_differences():
    game, costs, x0 = mlp_cost_game(3, 2, horizon=8)
    u = 0.3 * torch.randn(2, 8, 4, dtype=torch.float64)
    x = game.rollout(x0, u)
    # States only: controls come from inverting the double integrator.
    torch.testing.assert_close(demonstration_controls(game, x), u)
    p = costs[0].net[0].weight

    def f():
        return equilibrium_log_likelihood(game, x, None).per_game.sum()

    (grad,) = torch.autograd.grad(f(), p)
    assert float(grad.abs().max()) > 1e-6
    h = 1e-6
    for idx in [(0, 0), (3, 1), (7, 3)]:
        with torch.no_grad():
            p[idx] += h
            up = f()
            p[idx] -= 2 * h
            dn = f()
            p[idx] += h
        fd = float((up - dn) / (2 * h))
        assert abs(float(grad[idx]) - fd) <= 1e-4 * (1 + abs(fd))


def test_feature_cost_gives_the_solver_expansion_values():
    """The closed-form path and the no-grad (compiled) path agree on the value."""
    game, x0 = _navigation(b=2)
    with torch.no_grad():
        sol = solve_game(game, x0, SolverSettings(tolerance=1e-8))
        plain = equilibrium_log_likelihood(game, sol.states, sol.controls)
    lik = equilibrium_log_likelihood(game, sol.states, sol.controls)
    torch.testing.assert_close(lik.log_prob.detach(), plain.log_prob, rtol=1e-10, atol=1e-10)
    assert float(lik.offsets.detach().abs().max()) < 1e-6  # the equilibrium has a ~ 0


def test_ill_posed_games_are_flagged_not_nan():
    game, x0 = _navigation(b=2)
    cost = game.agents[0].cost
    assert isinstance(cost, FeatureCost)
    # A concave control cost makes agent 0's own-control problem ill-posed in game 1.
    w = game.params[0]["weights"].clone()
    w[1] = torch.tensor([1.0, 0.3, 0.5, -50.0], dtype=torch.float64)
    bad = _with(game, 0, "weights", w.requires_grad_(True))
    u = torch.ones(2, game.horizon, 4, dtype=torch.float64)
    x = game.rollout(x0, u)
    lik = equilibrium_log_likelihood(bad, x, u, settings=SolverSettings(convexify=False,
                                                                        max_regularization_increases=0))
    assert lik.ok.tolist() == [True, False]
    assert bool(torch.isfinite(lik.log_prob).all())
    (g,) = torch.autograd.grad(lik.per_game.sum(), w)
    assert bool(torch.isfinite(g).all()) and float(g[1].abs().max()) == 0.0


def test_bad_input_is_one_line_errors():
    game, x0 = _navigation(b=2)
    x = game.rollout(x0, torch.zeros(2, game.horizon, 4, dtype=torch.float64))
    with pytest.raises(MadgError):
        equilibrium_log_likelihood(game, x[:, :-1], None)
    with pytest.raises(MadgError):
        equilibrium_log_likelihood(game, x, None, temperature=0.0)
    xn = x.clone()
    xn[0, 3, 0] = float("nan")
    with pytest.raises(MadgError):
        equilibrium_log_likelihood(game, xn, None)
    # integer demonstrations: a one-line error (was index_add_'s dtype mismatch)
    with pytest.raises(MadgError, match="floating-point"):
        equilibrium_log_likelihood(game, x.long(), None)


def test_float32_demonstrations_of_a_float64_game_are_scored_in_float64():
    game, x0 = _navigation(b=2)
    x = game.rollout(x0, 0.1 * torch.ones(2, game.horizon, 4, dtype=torch.float64))
    ref = equilibrium_log_likelihood(game, x, None)
    low = equilibrium_log_likelihood(game, x.float(), None)
    assert low.log_prob.dtype == torch.float64
    torch.testing.assert_close(low.log_prob, ref.log_prob, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("convexify", [True, False])
def test_differentiable_expansion_equals_the_solver_expansion(convexify):
    """The out-of-place expansion is the forward solver's (same projection, same floor)."""
    from madg.solve.differentiable import differentiable_expansion
    from madg.solve.expand import expand_game

    game, x0 = _navigation(b=3)
    u = 0.5 * torch.randn(3, game.horizon, 4, dtype=torch.float64)
    x = game.rollout(x0, u)
    settings = SolverSettings(convexify=convexify)
    ref, _ = expand_game(game, x, u, convexify, settings.control_regularization)
    mine, bad = differentiable_expansion(game, x, u, settings)
    assert not bool(bad.any())
    for k in ("A", "B", "Q", "l", "R", "H", "r", "Q_T", "l_T"):
        torch.testing.assert_close(getattr(mine, k), getattr(ref, k), rtol=1e-10, atol=1e-10)
