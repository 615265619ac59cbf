"""Convergence contracts of solve_game beyond LQ games: a convex navigation game (the
paper's goal-distance and acceleration-norm features, double integrators, agents that do
not interact) has a unique equilibrium, which the solver must reach from a cold start;
the iteration budget is respected."""

from __future__ import annotations

import pytest
import torch

from madg.game.library import navigation_game
from madg.solve import SolverSettings, solve_game

F64 = torch.float64
MAX_MERIT = SolverSettings(merit="max", watchdog_after=0)
"""The solver as it was before "auto": the negative controls of the many-agent games."""


def _convex_navigation(T=10, dt=0.1):
    # weights (goal distance, inverse distance, acceleration norm) + control effort 1.0:
    # each agent's problem is strictly convex in its own controls and independent of the
    # other's (no inverse-distance term).
    goals = torch.tensor([[[5.0, 0.0], [0.0, 5.0]]], dtype=F64)
    w = torch.tensor([[[1.0, 0.0, 0.1], [1.0, 0.0, 0.1]]], dtype=F64)
    game = navigation_game(goals, w, horizon=T, dt=dt, control_effort=1.0)
    x0 = torch.tensor([[-5.0, 0.1, 0.0, 0.0, 0.0, -5.0, 0.0, 0.0]], dtype=F64)
    return game, x0


def test_convex_navigation_game_converges_from_rest():
    game, x0 = _convex_navigation()
    settings = SolverSettings(temperature=0.0, tolerance=1e-6, max_iterations=50)
    # Reference optimum: the same solver warm started near the optimum (accelerating at
    # ~0.2 m/s^2 toward the goal), where it converges easily.
    warm = torch.zeros(1, game.horizon, game.control_dim, dtype=F64)
    warm[..., 0] = warm[..., 3] = 0.2
    ref = solve_game(game, x0, settings, warm_start=warm)
    assert bool(ref.converged.all())
    # The goal pull exceeds the acceleration-norm threshold: the optimum does accelerate.
    assert float(ref.controls[0, 0, 0]) > 0.1

    cold = solve_game(game, x0, settings)  # zero initial controls
    assert bool(cold.converged.all()), (
        f"cold start stopped at residual {cold.residual.tolist()} after "
        f"{cold.iterations.tolist()} iterations, controls up to "
        f"{cold.controls.abs().max().item():.2e} (optimum {ref.controls.abs().max().item():.2e})"
    )
    torch.testing.assert_close(cold.controls, ref.controls, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(cold.costs, ref.costs, rtol=1e-8, atol=1e-8)


def test_iterations_respect_max_iterations():
    """SolverSettings.max_iterations: 'Most LQ solves per game (the first ... included)'."""
    goals = torch.tensor([[[5.0, 0.0], [0.0, 5.0]]], dtype=F64)
    w = torch.tensor([[[1.0, 1.0, 0.1], [1.0, 1.0, 0.1]]], dtype=F64)
    game = navigation_game(goals, w, horizon=10, dt=0.5, control_effort=0.5)
    x0 = torch.tensor([[-5.0, 0.0, 0.0, 0.0, 0.0, -5.0, 0.0, 0.0]], dtype=F64)
    for k in (1, 2, 3):
        sol = solve_game(game, x0, SolverSettings(max_iterations=k))
        assert int(sol.iterations.max()) <= k, (k, sol.iterations.tolist())


def test_extrapolation_converges_the_eight_agent_circle_to_the_same_equilibrium():
    # The benchmark's first 8-agent circle game converges linearly (residual ratio ~0.87
    # a full step): the plain iteration needs 51 iterations, so it misses a budget of 50
    # (the negative control); the extrapolated steps reach the same equilibrium in fewer.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(agents=8, batch=1, horizon=60, seed=0)
    # (watchdog_after explicit, as auto resolves it: no continuation of unconverged games)
    plain = solve_game(game, x0, SolverSettings(max_extrapolation=1.0, watchdog_after=3))
    assert not bool(plain.converged.all())
    fast = solve_game(game, x0, SolverSettings())
    assert bool(fast.converged.all())
    assert int(fast.iterations[0]) <= 35
    ref = solve_game(game, x0, SolverSettings(max_extrapolation=1.0, max_iterations=80))
    assert bool(ref.converged.all())
    # Both within the tolerance of the equilibrium: their nominals agree closely.
    assert float((fast.controls - ref.controls).abs().max()) < 1e-2


def test_watchdog_steps_unstall_a_creeping_eight_agent_game():
    # Game 25 of the benchmark's 8-agent circle: after 3 iterations no step size lowers
    # the residual and the least-worsening forced step (2^-8) creeps until the game
    # stalls (the negative control); watchdog steps (the longest within twice the
    # residual) after 10 such iterations get it out and it converges.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(agents=8, batch=26, horizon=60, seed=0)
    one = torch.tensor([25])
    game, x0 = game.select(one), x0[one]
    assert not bool(solve_game(game, x0, MAX_MERIT).converged.all())
    sol = solve_game(game, x0, SolverSettings(merit="max", watchdog_after=10))
    assert bool(sol.converged.all())
    assert float(sol.residual[0]) < 1e-3


def test_l2_merit_converges_a_game_the_max_merit_stalls():
    # Game 47 of the benchmark's 100 8-agent circle games: with steps that must lower the
    # max-norm residual it stalls near 1 (the negative control); with the l2 merit the
    # LQ steps keep making progress and it reaches the tolerance in the max norm.

    from madg.errors import InvalidValueError
    from madg.solve.benchmark import crossing_benchmark_game

    with pytest.raises(InvalidValueError, match="merit"):
        SolverSettings(merit="sum")
    game, x0 = crossing_benchmark_game(agents=8, batch=100, horizon=60, seed=0)
    one = torch.tensor([47])
    game, x0 = game.select(one), x0[one]
    stalled = solve_game(game, x0, MAX_MERIT)
    assert not bool(stalled.converged.all()) and float(stalled.residual[0]) > 0.1
    sol = solve_game(game, x0, SolverSettings(merit="l2", watchdog_after=0))
    assert bool(sol.converged.all())
    # Converged means the max norm, whatever the merit.
    y = float(sol.residual[0])
    assert y < 1e-3


def test_watchdog_full_step_converges_a_game_the_l2_merit_stalls():
    # Game 77 of the benchmark's 78 8-agent circle games (seed 1): with the l2 merit no
    # step size along the LQ step lowers the merit from iteration 10 on (the merit rises
    # with the step), so it stalls at ~1.4 (the negative control). Watchdog steps that may
    # be the full step (the longest within twice the merit) leave the stall and the game
    # converges in the max norm.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(agents=8, batch=78, horizon=60, seed=1)
    one = torch.tensor([77])
    game, x0 = game.select(one), x0[one]
    stalled = solve_game(game, x0, SolverSettings(merit="l2", watchdog_after=0,
                                                  max_iterations=20))
    assert not bool(stalled.converged.all()) and float(stalled.residual[0]) > 0.1
    sol = solve_game(game, x0, SolverSettings(merit="l2", watchdog_after=3))
    assert bool(sol.converged.all()), (sol.iterations.tolist(), sol.residual.tolist())
    assert float(sol.residual[0]) < 1e-3
    # The default for 8 agents ("auto") is that setting: the same solution.
    auto = solve_game(game, x0)
    assert torch.equal(auto.states, sol.states) and bool(auto.converged.all())


def test_auto_merit_resolves_by_agent_count():
    from madg.errors import InvalidValueError

    two, three = SolverSettings().for_agents(2), SolverSettings().for_agents(3)
    assert (two.merit, two.watchdog_after) == ("max", 0)
    assert (three.merit, three.watchdog_after) == ("l2", 3)
    # Explicit values are kept.
    assert SolverSettings(merit="l2").for_agents(2).watchdog_after == 0
    assert SolverSettings(watchdog_after=5).for_agents(8).watchdog_after == 5
    assert SolverSettings(merit="max").for_agents(8).merit == "max"
    with pytest.raises(InvalidValueError, match="merit"):
        SolverSettings(merit="l3")


def test_auto_merit_leaves_two_agent_games_unchanged():
    # Two agents keep the max merit without watchdog steps: bit for bit.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(agents=2, batch=16, horizon=40, seed=3)
    a = solve_game(game, x0)
    b = solve_game(game, x0, SolverSettings(merit="max", watchdog_after=0))
    assert torch.equal(a.states, b.states) and torch.equal(a.controls, b.controls)


def test_extrapolation_resolves_by_agent_count():
    from madg.errors import InvalidValueError

    two, four = SolverSettings().for_agents(2), SolverSettings().for_agents(4)
    assert (two.extrapolate_after, two.extrapolate_rate) == (15, 0.7)
    assert (four.extrapolate_after, four.extrapolate_rate) == (6, 0.4)
    kept = SolverSettings(extrapolate_after=9, extrapolate_rate=0.6).for_agents(4)
    assert (kept.extrapolate_after, kept.extrapolate_rate) == (9, 0.6)
    with pytest.raises(InvalidValueError, match="extrapolate_rate"):
        SolverSettings(extrapolate_rate=1.5)


def test_early_extrapolation_saves_iterations_of_four_agents_at_the_same_equilibrium():
    # The 4-agent circle converges linearly at r ~ 0.6 from about its fifth iteration:
    # extrapolating from the sixth (the default for three or more agents) takes fewer
    # iterations than the two-agent thresholds (from the 15th, r >= 0.7; the negative
    # control) and ends at the same equilibrium, within the tolerance's reach.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(agents=4, batch=12, horizon=60, seed=0)
    late = solve_game(game, x0, SolverSettings(extrapolate_after=15, extrapolate_rate=0.7))
    early = solve_game(game, x0)
    assert bool(late.converged.all()) and bool(early.converged.all())
    saved = late.iterations.double().mean() - early.iterations.double().mean()
    assert float(saved) >= 2.0, (late.iterations.tolist(), early.iterations.tolist())
    tight = solve_game(game, x0, SolverSettings(tolerance=1e-8, max_iterations=100))
    assert bool(tight.converged.all())
    # Both are within the tolerance of the same equilibrium (positions within 1 cm).
    for sol in (late, early):
        assert float((sol.states - tight.states).abs().max()) < 1e-2
