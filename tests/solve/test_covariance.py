"""The ECE covariance: Sigma^i_t = tau (R^ii_t + B^i_t'Z^i_{t+1}B^i_t)^-1 per agent, zero
across agents; temperature 0 gives zero covariance and the same (Nash) mean; sampled
controls have that covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from madg.game import Agent, Game, LinearDynamics, QuadraticCost
from madg.game.library import MAXENT_MADG_WEIGHTS, MAXENT_MADG_X0, maxent_madg_game
from madg.solve import SolverSettings, simulate, solve_game, solve_lq_game
from madg.solve.expand import expand_game


def _game_with_cross_terms(make_lq, random_lq, seed, dims, n, T):
    rng = np.random.default_rng(seed)
    prob = random_lq(rng, n, dims, coupling=0.2)
    N, M = len(dims), sum(dims)
    lq = make_lq(
        prob["A"], prob["B"], prob["Q"], prob["R"], 2 * prob["Q"], dims, horizon=T,
        l=rng.standard_normal((N, n)), H=0.1 * rng.standard_normal((N, M, n)),
        r=rng.standard_normal((N, M)),
    )
    return lq, prob


def expected_covariance(R, B, Z, dims, tau):
    """Block-diagonal tau (R^ii + B^i'Z^i_{t+1}B^i)^-1 for every step, in numpy:
    R (T, N, M, M), B (T, n, M), Z (T+1, N, n, n) -> (T, M, M)."""
    T, M = B.shape[0], B.shape[-1]
    s = np.cumsum([0, *dims])
    out = np.zeros((T, M, M))
    for t in range(T):
        for i in range(len(dims)):
            sl = slice(s[i], s[i + 1])
            Bi = B[t][:, sl]
            out[t, sl, sl] = tau * np.linalg.inv(R[t, i][sl, sl] + Bi.T @ Z[t + 1, i] @ Bi)
    return out


@pytest.mark.parametrize("dims,n", [((1, 1), 3), ((2, 1, 2), 4)])
def test_lq_covariance_identity_and_zero_temperature(make_lq, random_lq, dims, n):
    T, tau = 6, 0.7
    lq, _ = _game_with_cross_terms(make_lq, random_lq, 0, dims, n, T)
    hot = solve_lq_game(lq, temperature=tau)
    cov = expected_covariance(lq.R[0].numpy(), lq.B[0].numpy(), hot.Z[0].numpy(), dims, tau)
    np.testing.assert_allclose(hot.covariance[0].numpy(), cov, rtol=1e-10, atol=1e-12)
    # Each block is a proper covariance.
    assert np.linalg.eigvalsh(cov).min() > 0

    cold = solve_lq_game(lq, temperature=0.0)
    assert bool((cold.covariance == 0).all())
    for k in ("P", "a", "Z", "zeta"):
        torch.testing.assert_close(getattr(cold, k), getattr(hot, k), rtol=0, atol=0)
    # Negative control: the covariance scales with tau, so the identity at another tau fails.
    other = expected_covariance(lq.R[0].numpy(), lq.B[0].numpy(), hot.Z[0].numpy(), dims, 1.0)
    assert np.abs(hot.covariance[0].numpy() - other).max() > 1e-3


def _crossing(horizon=10):
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=torch.float64).unsqueeze(0)
    return maxent_madg_game(x0, horizon=horizon), x0


def first_step_values(sol):
    """Z^i_0 (B, N, n, n) whether value_matrices holds every step's or only step 0's."""
    Z = sol.value_matrices
    return Z[:, 0] if Z.ndim == 5 else Z


def unicycle_covariance(Z_next, game, tau, control_regularization):
    """tau (R^ii + B^i'Z^i B^i)^-1 per agent for the MaxEnt-MADG game, from hand-derived
    terms: the control-effort Hessian 2 w2 I (+ the solver's own-control regularization)
    and the unicycle input matrix (dt on the (v, theta) rows). Z_next (N, n, n)."""
    w = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=torch.float64)
    Bi = torch.zeros(4, 2, dtype=torch.float64)
    Bi[2, 0] = Bi[3, 1] = game.dt
    M = game.control_dim
    out = torch.zeros(M, M, dtype=torch.float64)
    for i, (xs, us) in enumerate(zip(game.state_slices, game.control_slices, strict=True)):
        S = (2 * w[i, 1] + control_regularization) * torch.eye(2, dtype=torch.float64)
        out[us, us] = tau * torch.linalg.inv(S + Bi.T @ Z_next[i][xs, xs] @ Bi)
    return out


def test_solve_game_covariance_identity_and_zero_temperature():
    game, x0 = _crossing()
    tau, T = 0.5, game.horizon
    base = SolverSettings(temperature=tau, tolerance=1e-10, max_iterations=50)
    hot = solve_game(game, x0, base)
    assert bool(hot.converged.all())
    reg = base.control_regularization
    # Last step: Z_T is the terminal cost Hessian; on agent i's own (v, theta) rows only
    # the tracking term 2 w1 acts (collision depends on positions only), so by hand
    # Sigma^i_{T-1} = tau / (2 w2 + reg + 2 w1 dt^2) I.
    w = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=torch.float64)
    for i, us in enumerate(game.control_slices):
        expected = tau / (2 * w[i, 1] + reg + 2 * w[i, 0] * game.dt**2)
        torch.testing.assert_close(
            hot.covariances[0, T - 1, us, us], expected * torch.eye(2, dtype=torch.float64),
            rtol=1e-9, atol=1e-12,
        )
    # Every step: Z_{t+1} from the LQ expansion at the returned nominal (what the solver's
    # last LQ solve saw), the rest by hand.
    lq, bad = expand_game(game, hot.states, hot.controls, True, reg)
    assert not bool(bad.any())
    Z = solve_lq_game(lq, temperature=tau).Z[0]
    torch.testing.assert_close(first_step_values(hot)[0], Z[0], rtol=1e-8, atol=1e-8)
    for t in range(T):
        torch.testing.assert_close(
            hot.covariances[0, t], unicycle_covariance(Z[t + 1], game, tau, reg),
            rtol=1e-8, atol=1e-12,
        )

    cold = solve_game(game, x0, SolverSettings(temperature=0.0, tolerance=1e-10, max_iterations=50))
    assert bool((cold.covariances == 0).all())
    assert cold.temperature == 0.0
    for k in ("states", "controls", "gains", "offsets", "value_matrices", "costs"):
        torch.testing.assert_close(getattr(cold, k), getattr(hot, k), rtol=1e-12, atol=1e-12)


def _empirical_check(errors, cov, num_se):
    """errors (S, M) samples of u - mean; cov (M, M). True where every entry of the
    empirical covariance (and mean) lies within num_se standard errors."""
    S = errors.shape[0]
    emp = errors.T @ errors / S  # the mean is known to be 0
    d = torch.diagonal(cov)
    se = torch.sqrt((d[:, None] * d[None, :] + cov**2) / S)
    mean_ok = bool((errors.mean(0).abs() <= num_se * torch.sqrt(d / S)).all())
    return bool(((emp - cov).abs() <= num_se * se).all()) and mean_ok


def test_sampled_controls_have_the_ece_covariance():
    game, x0 = _crossing()
    sol = solve_game(game, x0, SolverSettings(temperature=1.0, tolerance=1e-8))
    S = 4000
    many = sol.select(torch.zeros(S, dtype=torch.long))
    gen = torch.Generator().manual_seed(123)
    roll = simulate(game, many, generator=gen)
    assert roll.states.shape == (S, game.horizon + 1, game.state_dim)
    # Nothing else is random: the state at t=0 is x0 for all.
    assert bool((roll.states[:, 0] == x0).all())
    for t in (0, game.horizon // 2, game.horizon - 1):
        mean = many.mean_control(t, roll.states[:, t])
        err = roll.controls[:, t] - mean
        cov = sol.covariances[0, t]
        assert _empirical_check(err, cov, num_se=5.0), t
        # Negative control: a covariance 25% too large is detected with these samples.
        assert not _empirical_check(err, 1.25 * cov, num_se=5.0)

    # Temperature override: twice the temperature, twice the covariance.
    roll2 = simulate(game, many, temperature=2.0, generator=torch.Generator().manual_seed(5))
    err = roll2.controls[:, 0] - many.mean_control(0, roll2.states[:, 0])
    assert _empirical_check(err, 2.0 * sol.covariances[0, 0], num_se=5.0)
    assert not _empirical_check(err, sol.covariances[0, 0], num_se=5.0)


def test_sampled_controls_have_correlated_lq_covariance():
    """An LQ game whose per-agent covariances are strongly correlated (R^ii with large
    off-diagonals), so a wrong square root of Sigma (e.g. L'L for LL') is detected."""
    F64 = torch.float64
    Rii = torch.tensor([[1.0, 0.9], [0.9, 1.0]], dtype=F64)
    R = torch.block_diag(Rii, torch.tensor([[2.0, -1.7], [-1.7, 2.0]], dtype=F64))
    Q = torch.eye(4, dtype=F64)
    A = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=F64)
    Bi = torch.tensor([[1.0, 0.5], [0.3, 2.0]], dtype=F64)
    agents = tuple(
        Agent(LinearDynamics(A, Bi), QuadraticCost(Q=Q * (1 + i), R=R)) for i in range(2)
    )
    game = Game(agents=agents, horizon=3, dt=0.1)
    x0 = torch.tensor([[1.0, -1.0, 0.5, 2.0]], dtype=F64)
    sol = solve_game(game, x0, SolverSettings(temperature=0.5))
    cov = sol.covariances[0, 0]
    corr = cov[0, 1] / torch.sqrt(cov[0, 0] * cov[1, 1])
    assert abs(float(corr)) > 0.3  # genuinely correlated
    S = 4000
    many = sol.select(torch.zeros(S, dtype=torch.long))
    roll = simulate(game, many, generator=torch.Generator().manual_seed(9))
    for t in range(game.horizon):
        err = roll.controls[:, t] - many.mean_control(t, roll.states[:, t])
        assert _empirical_check(err, sol.covariances[0, t], num_se=5.0), t
        # A wrong square root gives a different covariance: detected.
        L = torch.linalg.cholesky(sol.covariances[0, t])
        assert not _empirical_check(err, L.T @ L, num_se=5.0), t


def test_zero_temperature_simulation_is_the_nominal_trajectory():
    game, x0 = _crossing()
    sol = solve_game(game, x0, SolverSettings(temperature=1.0, tolerance=1e-8))
    roll = simulate(game, sol, temperature=0.0, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(roll.states, sol.states, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(roll.controls, sol.controls, rtol=1e-12, atol=1e-12)
    # A temperature-0 solution has no covariance to sample from.
    cold = solve_game(game, x0, SolverSettings(temperature=0.0, tolerance=1e-8))
    with pytest.raises(ValueError, match="temperature 0"):
        simulate(game, cold, temperature=1.0)
    assert math.isclose(cold.temperature, 0.0)
