"""The one simulation: retries of unconverged games equal a solve with the larger budget,
the receding horizon with pre-drawn noise is the seeded simulation's loop, and noise of
zero (or the mean) gives the solver's nominal trajectory."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.errors import InvalidValueError
from madg.game.library import MAXENT_MADG_X0, maxent_madg_game
from madg.solve import SolverSettings, simulate_receding, solve_game
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.simulate import (
    DrawnNoise,
    GeneratorNoise,
    Sampling,
    policy_rollout,
    receding_horizon,
    solve_retrying,
)

F64 = torch.float64


def _games(b: int = 4, horizon: int = 12):
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0).repeat(b, 1)
    x0[:, 1] += torch.linspace(-0.5, 0.5, b, dtype=F64)
    return maxent_madg_game(x0, horizon=horizon), x0


def test_a_converged_retry_is_the_solve_with_the_larger_budget():
    game, x0 = crossing_benchmark_game(agents=2, batch=6, horizon=20)
    few = SolverSettings(max_iterations=3)
    first = solve_game(game, x0, few)
    assert not bool(first.converged.all())
    out = solve_retrying(game, x0, few, retries=2)
    bad = torch.nonzero(~first.converged).flatten()
    assert out.retried.tolist() == (~first.converged).tolist()
    sol = out.solution
    assert bool(sol.converged.all())
    for i in bad.tolist():
        # The budget that converged it: 2^r times the iterations for the r-th retry.
        for r in (1, 2):
            alone = solve_game(game.select(torch.tensor([i])), x0[i : i + 1],
                               replace(few, max_iterations=3 * 2**r))
            if bool(alone.converged[0]):
                break
        assert torch.equal(sol.states[i], alone.states[0])
        assert torch.equal(sol.controls[i], alone.controls[0])
        assert int(sol.iterations[i]) > int(first.iterations[i])
    good = torch.nonzero(first.converged).flatten()
    assert torch.equal(sol.states[good], first.states[good])
    assert torch.equal(sol.iterations[good], first.iterations[good])
    with pytest.raises(InvalidValueError, match="retries"):
        solve_retrying(game, x0, few, retries=-1)


def test_no_retries_is_one_solve():
    game, x0 = crossing_benchmark_game(agents=2, batch=6, horizon=20)
    few = SolverSettings(max_iterations=3)
    out = solve_retrying(game, x0, few, retries=0)
    first = solve_game(game, x0, few)
    assert not bool(first.converged.all())
    assert torch.equal(out.solution.states, first.states)
    assert torch.equal(out.solution.converged, first.converged)
    assert not bool(out.retried.any())


def test_receding_horizon_with_drawn_noise_is_the_seeded_simulation():
    """Pre-drawn noise of zero around the mean is the noise-free receding simulation,
    and a seeded generator gives the same numbers through both entry points."""
    game, x0 = _games(b=3, horizon=8)
    settings = SolverSettings(temperature=0.0, max_iterations=20)
    steps, window, M = 4, 5, game.control_dim
    zero = DrawnNoise(torch.zeros(3, steps, M, dtype=F64))
    roll = receding_horizon(game, x0, steps, window, settings, Sampling(std=1.0), zero)
    ref = simulate_receding(game, x0, steps, window, settings, control_noise=0.0)
    assert torch.equal(roll.states, ref.states)
    assert torch.equal(roll.iterations, ref.iterations)
    assert roll.retried is not None and ref.retried is None
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = receding_horizon(game, x0, steps, window, settings, Sampling(std=0.3),
                         GeneratorNoise(g1), process_noise=0.01)
    b = simulate_receding(game, x0, steps, window, settings, control_noise=0.3,
                          process_noise=0.01, generator=g2)
    assert torch.equal(a.states, b.states) and torch.equal(a.controls, b.controls)
    assert not torch.equal(a.states, roll.states)


def test_policy_rollout_of_the_mean_is_the_nominal_trajectory():
    game, x0 = _games(b=2, horizon=6)
    sol = solve_game(game, x0, SolverSettings(temperature=0.5))
    eps = torch.randn(2, 6, game.control_dim, generator=torch.Generator().manual_seed(0),
                      dtype=F64)
    states, controls = policy_rollout(game, sol, x0, Sampling(), DrawnNoise(eps))
    torch.testing.assert_close(states, sol.states, rtol=0, atol=1e-12)
    torch.testing.assert_close(controls, sol.controls, rtol=0, atol=1e-12)
    noisy, _ = policy_rollout(game, sol, x0, Sampling(covariance_scale=1.0), DrawnNoise(eps))
    assert not torch.allclose(noisy, sol.states)
    with pytest.raises(InvalidValueError, match="not both"):
        Sampling(covariance_scale=1.0, std=1.0)


def test_continuing_retries_start_from_the_last_attempt():
    """With continue_last, retry r is the solve with 2^r times the iterations warm
    started by the previous attempt's controls (as the oracle continues a game), and a
    retried game keeps its last attempt even when it did not converge."""
    game, x0 = crossing_benchmark_game(agents=2, batch=6, horizon=20)
    few = SolverSettings(max_iterations=2)
    first = solve_game(game, x0, few)
    bad = torch.nonzero(~first.converged).flatten()
    assert bad.numel() > 0
    out = solve_retrying(game, x0, few, retries=1, continue_last=True)
    again = solve_game(game.select(bad), x0[bad], replace(few, max_iterations=4),
                       warm_start=first.controls[bad])
    assert torch.equal(out.solution.states[bad], again.states)
    assert torch.equal(out.solution.converged[bad], again.converged)
    assert torch.equal(out.solution.iterations[bad], first.iterations[bad] + again.iterations)
