"""The default solver's second chance for unconverged games
(:mod:`madg.solve.retry`): a crossing game solved from its state at step 20 stalls with
the max merit alone (the negative control) and converges to the data's path with the
retry's watchdog steps; an 8-agent game at the iteration cap converges when it goes on
from its last iterate; games that converge are left bit for bit as they were."""

from __future__ import annotations

import torch
from torch import Tensor

from madg.data.generate import GenerateSettings, generate
from madg.data.scenarios import data_game
from madg.evaluate.baselines.oracle import joint_states, window_game
from madg.solve import SolverSettings, solve_game

NO_RETRY = SolverSettings(merit="max", watchdog_after=0)
"""The default's merit, explicit: no retry."""


def _from_step_20(episodes: list[int]):
    # Episode 87 of the crossing (seed 0) is the same in a 90-episode set as in the
    # study's 500: a stall of the oracle at k = 20 in `madg run --full`.
    data = generate(GenerateSettings(scenario="crossing", episodes=90, seed=0))
    e = torch.tensor(episodes)
    game = window_game(data_game(data, e), 20, data.horizon - 20)
    return game, joint_states(data.states[e, 20]), data.states[e, 21:]


def test_a_stalled_two_agent_game_is_retried_with_watchdog_steps() -> None:
    game, x, truth = _from_step_20([87])
    stalled = solve_game(game, x, NO_RETRY)
    assert not bool(stalled.converged.all()) and float(stalled.residual[0]) > 1.0
    sol = solve_game(game, x)
    assert bool(sol.converged.all()) and float(sol.residual[0]) < 1e-3
    assert int(sol.iterations[0]) > int(stalled.iterations[0])  # both solves counted
    path = sol.states[:, 1:].reshape(1, -1, 2, 4)[..., :2]
    ade = float((path - truth[..., :2]).norm(dim=-1).mean())
    off = float((stalled.states[:, 1:].reshape(1, -1, 2, 4)[..., :2] - truth[..., :2])
                .norm(dim=-1).mean())
    assert ade < 0.1 < 1.0 < off


def test_the_retry_leaves_converged_games_as_they_were() -> None:
    game, x, _ = _from_step_20([3, 87, 5])
    both = solve_game(game, x)
    alone = solve_game(game, x, NO_RETRY)
    assert bool(both.converged.all()) and not bool(alone.converged[1])
    for g in (0, 2):
        assert torch.equal(both.states[g], alone.states[g])
        assert torch.equal(both.gains[g], alone.gains[g])


def test_unconverged_many_agent_games_continue_from_their_last_iterate() -> None:
    # Game 33 of the 8-agent benchmark circle (seed 1) is at residual 0.04 after the 50
    # iterations; game 0 converges in them. (A game's solve does not depend on its batch.)
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(8, 100, 60, 1, "cpu", torch.float64)
    e = torch.tensor([0, 33])
    game, x0 = game.select(e), x0[e]
    capped = solve_game(game, x0, SolverSettings(watchdog_after=3))  # explicit: no retry
    assert bool(capped.converged[0]) and not bool(capped.converged[1])
    assert int(capped.iterations[1]) == 50
    sol = solve_game(game, x0)
    assert bool(sol.converged.all())
    assert int(sol.iterations[1]) > 50  # both solves counted
    assert torch.equal(sol.states[0], capped.states[0])
    assert torch.equal(sol.gains[0], capped.gains[0])
    assert float(sol.residual[1]) < 1e-3 < float(capped.residual[1])


def test_many_agent_games_that_never_converge_keep_the_attempt_closest_to_an_equilibrium(
) -> None:
    # Capped at 6 iterations, neither game of the 8-agent circle converges in any of the
    # three attempts: the l2 merit's solve, its continuation, the max merit's solve. Each
    # game keeps the attempt with the lowest residual, whichever that is.
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(8, 100, 60, 1, "cpu", torch.float64)
    e = torch.tensor([0, 33, 7])
    game, x0 = game.select(e), x0[e]
    l2 = SolverSettings(max_iterations=6, merit="l2", watchdog_after=3)
    first = solve_game(game, x0, l2)
    tries = [first, solve_game(game, x0, l2, warm_start=first),
             solve_game(game, x0, SolverSettings(max_iterations=6, merit="max",
                                                 watchdog_after=0))]
    assert not any(bool(t.converged.any()) for t in tries)
    sol = solve_game(game, x0, SolverSettings(max_iterations=6))
    residuals = torch.stack([t.residual for t in tries])  # (3, games)
    best = residuals.argmin(0)
    assert float(sol.residual.max()) > 1e-3  # none converged
    for g in range(3):
        assert torch.equal(sol.residual[g], residuals[best[g], g])
        assert torch.equal(sol.states[g], tries[int(best[g])].states[g])
    assert set(best.tolist()) != {0}  # a negative control: not just the first solve's


def test_a_later_attempt_replaces_only_the_games_it_brings_closer_to_an_equilibrium() -> None:
    from dataclasses import replace

    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.retry import _closer

    game, x0 = crossing_benchmark_game(3, 4, 40, 0, "cpu", torch.float64)
    sol = solve_game(game, x0, SolverSettings(max_iterations=2, merit="max",
                                              watchdog_after=0))
    assert not bool(sol.converged.any())
    lower = torch.tensor([True, False, True, False])

    def attempt(sub, x, index):  # the same games moved, their residual halved or doubled
        assert torch.equal(index, torch.arange(4))
        s = sol.select(index)
        return replace(s, states=s.states + 1.0,
                       residual=torch.where(lower, 0.5, 2.0) * s.residual)

    out = _closer(game, x0, sol, attempt)
    for g in range(4):
        kept = torch.equal(out.states[g], sol.states[g])
        assert kept != bool(lower[g])
        assert int(out.iterations[g]) == (4 if lower[g] else 2)


def test_games_near_an_equilibrium_are_not_given_the_max_merits_solve() -> None:
    # The max merit's solve is for games far from an equilibrium (residual above FAR
    # tolerances); a game converging slowly is left with its continuation's iterate.
    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.retry import _closer

    game, x0 = crossing_benchmark_game(3, 4, 40, 0, "cpu", torch.float64)
    sol = solve_game(game, x0, SolverSettings(max_iterations=2, merit="max",
                                              watchdog_after=0))
    r = sol.residual
    cut = float(r.median())
    seen: list[Tensor] = []

    def attempt(sub, x, index):
        seen.append(index)
        return sol.select(index)

    assert _closer(game, x0, sol, attempt, above=float(r.max())) is sol and not seen
    _closer(game, x0, sol, attempt, above=cut)
    assert torch.equal(seen[0], torch.nonzero(r > cut).flatten())
