"""MaxEnt-MADG's two-agent crossing: unicycles from (-4, 0) heading east and (0, -4)
heading north at 1.33 m/s, the prior work's costs and weights. Their straight-line
references meet at the origin at the same time, so only the collision cost keeps them
apart."""

from __future__ import annotations

import torch

from madg.game.library import MAXENT_MADG_WEIGHTS, MAXENT_MADG_X0, maxent_madg_game
from madg.solve import SolverSettings, simulate, solve_game

F64 = torch.float64
RADIUS = 0.25


def _min_distance(states):
    """Smallest distance (B,) between the two agents' positions over time."""
    return (states[..., 0:2] - states[..., 4:6]).norm(dim=-1).amin(-1)


def test_crossing_game_converges_and_agents_keep_apart():
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0)
    assert x0[0].tolist()[:4] == [-4.0, 0.0, 1.33, 0.0]
    assert x0[0, 4:7].tolist() == [0.0, -4.0, 1.33] and abs(x0[0, 7].item() - torch.pi / 2) < 1e-12
    game = maxent_madg_game(x0, horizon=60, radius=RADIUS)
    settings = SolverSettings(temperature=1.0)
    sol = solve_game(game, x0, settings)
    assert bool(sol.converged.all()) and not bool(sol.failed.any())
    assert float(sol.residual.max()) < settings.tolerance
    for v in (sol.states, sol.controls, sol.gains, sol.covariances, sol.costs):
        assert bool(torch.isfinite(v).all())
    assert float(_min_distance(sol.states)[0]) > 2 * RADIUS
    # The returned strategy in absolute coordinates reproduces the nominal controls and
    # the nominal trajectory is a rollout of them.
    u = -(sol.gains @ sol.states[:, :-1].unsqueeze(-1)).squeeze(-1) - sol.offsets
    torch.testing.assert_close(u, sol.controls, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(game.rollout(x0, sol.controls), sol.states, rtol=1e-12, atol=1e-12)

    # Negative control: the references collide, and so do agents that ignore collisions.
    ref = torch.cat([game.params[0]["reference"], game.params[1]["reference"]], dim=-1)
    assert float(_min_distance(ref)[0]) < 2 * RADIUS
    w = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=F64)
    w[:, 2] = 0.0
    blind = solve_game(maxent_madg_game(x0, w, horizon=60, radius=RADIUS), x0, settings)
    assert float(_min_distance(blind.states)[0]) < 2 * RADIUS


def test_crossing_game_mean_rollout_reproduces_the_nominal():
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0)
    game = maxent_madg_game(x0, horizon=30, radius=RADIUS)
    sol = solve_game(game, x0)
    roll = simulate(game, sol, temperature=0.0)
    torch.testing.assert_close(roll.states, sol.states, rtol=1e-10, atol=1e-10)
