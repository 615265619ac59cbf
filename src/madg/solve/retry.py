"""The second chance of :func:`madg.solve.solve_game` under the default
``merit="auto"``: games of one or two agents that end unconverged (stalled, not failed)
are solved again with watchdog steps after 3 worsening iterations, and keep the new
solution where it converged.

Watchdog steps are off for these games by default because they change the path of some
games that do converge without them (within the tolerance; the data sets stay bit for
bit). A game that stalls has no converged path to keep. Measured on the crossing's test
episodes solved from their state at step 20 (the oracle of ``madg run --full``): 3 of
100 stall at residuals 1.9-2.7, their predicted paths 1.6-2.6 m off; with watchdog steps
all three converge, 0.03-0.04 m off.

Games of three or more agents take watchdog steps from the start under ``"auto"``, so
their retry is a continuation instead: those that end unconverged (at the iteration cap,
or stalled) are solved again warm-started from their last iterate, for another
``max_iterations``. Measured on the 8-agent circle (100 games, seeds 0-4): 491 of 500
converged in 50 iterations, their residuals 0.004-0.5 at the cap, still falling; with
100 iterations seed 1 converges all and seed 4 all but one (BENCHMARKS.md).
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.solution import GameSolution, SolverSettings

RETRY_WATCHDOG = 3
"""Worsening iterations before a watchdog step in the retry."""


def retry_unconverged(game: Game, x0: Tensor, settings: SolverSettings,
                  warm_start: GameSolution | Tensor | None, sol: GameSolution) -> GameSolution:
    """``sol`` with its unconverged games (not converged, not failed) replaced by a
    second solve where that one converged; iterations count both solves. Games of one or
    two agents are solved again with watchdog steps (from the same warm start), games of
    three or more continue from their last iterate with the same settings."""
    from madg.solve.ilq import _solve

    stalled = torch.nonzero(~sol.converged & ~sol.failed).flatten()
    if stalled.numel() == 0:
        return sol
    sub = game.select(stalled) if game.batch_size > 1 else game
    warm: GameSolution | Tensor | None = warm_start
    if isinstance(warm_start, GameSolution):
        warm = warm_start.select(stalled)
    elif isinstance(warm_start, Tensor) and warm_start.ndim == 3:
        warm = warm_start[stalled]
    x = game.check_state(x0)[stalled]
    if game.num_agents >= 3:  # watchdog steps already: go on from where they stopped
        again = _solve(sub, x, settings, sol.select(stalled))
    else:
        again = _solve(sub, x, replace(settings, watchdog_after=RETRY_WATCHDOG), warm)
    took = torch.nonzero(again.converged).flatten()
    if took.numel() == 0:
        return sol
    again = again.select(took)
    again = replace(again, iterations=again.iterations + sol.iterations[stalled[took]])
    return sol.replace_games(stalled[took], again)
