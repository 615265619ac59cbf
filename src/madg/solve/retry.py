"""The second chance of :func:`madg.solve.solve_game` under the default
``merit="auto"``: games that end unconverged (stalled or capped, not failed) are solved
again, and each keeps the attempt that ended closest to an equilibrium (the lowest
residual; a converged attempt always does).

Games of one or two agents are solved again with watchdog steps after 3 worsening
iterations. Watchdog steps are off for these games by default because they change the
path of some games that do converge without them (within the tolerance; the data sets
stay bit for bit). A game that stalls has no converged path to keep. Measured on the
crossing's test episodes solved from their state at step 20 (the oracle of ``madg run
--full``): 3 of 100 stall at residuals 1.9-2.7, their predicted paths 1.6-2.6 m off; with
watchdog steps all three converge, 0.03-0.04 m off.

Games of three or more agents take watchdog steps from the start under ``"auto"``, so
their retry is a continuation instead: those that end unconverged are solved again
warm-started from their last iterate, for another ``max_iterations``. Measured on the
8-agent circle (100 games, seeds 0-4): 491 of 500 converged in 50 iterations, their
residuals 0.004-0.5 at the cap, still falling; with 100 iterations seed 1 converges all
and seed 4 all but one (BENCHMARKS.md). Those still unconverged and far from it (residual
above ``FAR`` = 10 tolerances) are solved once more under the max merit without watchdog
steps (the two-agent default) from the same warm start: a game with no equilibrium the
solver can reach walks away from its start under the l2 merit, where the max merit stops
near it. Measured on a learned game of three unicycles (states-only data, val split, 20
games, none of which converges): residuals median 0.99 under the l2 merit, 0.20 under
the max merit; ADE 0.96 and 0.62. (The one game of the 8-agent seeds left unconverged
ends at 0.004: without the bound its max-merit solve alone cost 5 s, 1.22x the 100
games' solve.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.solution import GameSolution, SolverSettings

RETRY_WATCHDOG = 3
"""Worsening iterations before a watchdog step in the retry."""

FAR = 10.0
"""From three agents, games the continuation leaves at residuals above this many
tolerances get the max merit's solve (closer ones are converging slowly: a solve of one
8-agent game alone costs several seconds)."""


def retry_unconverged(game: Game, x0: Tensor, settings: SolverSettings,
                      warm_start: GameSolution | Tensor | None, sol: GameSolution) -> GameSolution:
    """``sol`` with each unconverged game (not converged, not failed) replaced by a later
    attempt's solution where that one ended closer to an equilibrium (a lower residual:
    every converged attempt, and among unconverged ones the closest); iterations count
    the attempts a kept solution took. Games of one or two agents are solved again with
    watchdog steps (from the same warm start). Games of three or more continue from their
    last iterate with the same settings, and those still unconverged, at residuals above
    ``FAR`` tolerances, are solved once more under the max merit without watchdog steps
    (from the same warm start)."""
    from madg.solve.ilq import _solve

    if game.num_agents >= 3:  # watchdog steps already: go on from where they stopped
        first = sol
        sol = _closer(game, x0, first, lambda sub, x, idx: _solve(sub, x, settings,
                                                                   first.select(idx)))
        return _closer(game, x0, sol, lambda sub, x, idx: _solve(
            sub, x, replace(settings, merit="max", watchdog_after=0),
            _select_warm(warm_start, idx)), above=FAR * settings.tolerance)
    return _closer(game, x0, sol, lambda sub, x, idx: _solve(
        sub, x, replace(settings, watchdog_after=RETRY_WATCHDOG), _select_warm(warm_start, idx)))


def _select_warm(warm_start: GameSolution | Tensor | None,
                 index: Tensor) -> GameSolution | Tensor | None:
    """The warm start of the games ``index``."""
    if isinstance(warm_start, GameSolution):
        return warm_start.select(index)
    if isinstance(warm_start, Tensor) and warm_start.ndim == 3:
        return warm_start[index]
    return warm_start


def _closer(game: Game, x0: Tensor, sol: GameSolution,
            attempt: Callable[[Game, Tensor, Tensor], GameSolution],
            above: float = 0.0) -> GameSolution:
    """``sol`` with its unconverged games (those at residuals above ``above``) solved
    again by ``attempt(sub_game, x0, index)``, each kept where it ended at a lower
    residual (converged ones always do)."""
    index = torch.nonzero(~sol.converged & ~sol.failed & (sol.residual > above)).flatten()
    if index.numel() == 0:
        return sol
    sub = game.select(index) if game.batch_size > 1 else game
    again = attempt(sub, game.check_state(x0)[index], index)
    took = torch.nonzero(again.residual < sol.residual[index]).flatten()
    if took.numel() == 0:
        return sol
    again = again.select(took)
    again = replace(again, iterations=again.iterations + sol.iterations[index[took]])
    return sol.replace_games(index[took], again)
