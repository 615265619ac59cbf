"""The solver's data carry no hidden state: the LQ game's stage storage and sparsity
patterns are declared fields (checked when a game is built through the constructor),
results are merged by methods that return new values, and the kernels' thread count is
scoped to a block rather than a module global."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.errors import InvalidValueError
from madg.game.library import MAXENT_MADG_X0, maxent_madg_game
from madg.solve import SolverSettings, kernels, solve_game, solve_lq_game
from madg.solve.expand import expand_game

F64 = torch.float64


def _expansion(b: int = 3, horizon: int = 5):
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0).repeat(b, 1)
    x0[:, 0] += torch.linspace(-0.2, 0.2, b, dtype=F64)
    game = maxent_madg_game(x0, horizon=horizon)
    u = 0.1 * torch.ones(b, horizon, game.control_dim, dtype=F64)
    x = game.rollout(x0, u)
    lq, bad = expand_game(game, x, u)
    assert not bool(bad.any())
    return lq


def test_expansion_declares_its_stage_and_patterns():
    lq = _expansion()
    assert lq.stage is not None and lq.pattern is not None
    n = lq.Q.shape[-1]
    assert torch.equal(lq.stage[..., :n, :n], lq.Q)
    # Every entry outside the pattern is zero (the compiled pass reads only the pattern).
    outside = torch.from_numpy(~lq.pattern).expand_as(lq.stage)
    assert float(lq.stage[outside].abs().max()) == 0.0
    # The sub-batch keeps the declared fields.
    sub = lq.select(torch.tensor([2, 0]))
    assert sub.stage is not None and torch.equal(sub.stage, lq.stage[[2, 0]])
    assert sub.pattern is lq.pattern and sub.dyn_patterns is lq.dyn_patterns


def test_replacing_a_matrix_of_an_expansion_needs_stage_none():
    """A game whose Q no longer is a view of its stage storage is refused (the LQ pass
    would read the stale storage), and solves as an independent game with stage=None."""
    lq = _expansion()
    Q = lq.Q.clone()
    Q[..., 0, 0] += 1.0
    with pytest.raises(InvalidValueError, match="LQGame.Q is not a view of LQGame.stage"):
        replace(lq, Q=Q)
    fresh = replace(lq, Q=Q, stage=None, pattern=None)
    base = solve_lq_game(replace(lq, Q=lq.Q.clone(), stage=None, pattern=None), check=False)
    assert not torch.allclose(solve_lq_game(fresh, check=False).P, base.P)
    # Without its stage the same game solves to the same numbers.
    torch.testing.assert_close(base.P, solve_lq_game(lq, check=False).P, rtol=1e-10,
                               atol=1e-10)


def test_lq_solution_replace_games_returns_a_new_value():
    lq = _expansion(b=4)
    sol = solve_lq_game(lq, check=False)
    other = solve_lq_game(lq.select(torch.tensor([3, 1])), check=False, temperature=2.0)
    before = sol.P.clone()
    merged = sol.replace_games(torch.tensor([0, 2]), other)
    assert torch.equal(sol.P, before)  # the original is untouched
    assert torch.equal(merged.P[[0, 2]], other.P)
    assert torch.equal(merged.P[[1, 3]], sol.P[[1, 3]])
    assert merged.covariance is not None and other.covariance is not None
    assert torch.equal(merged.covariance[[0, 2]], other.covariance)


def test_game_solution_replace_games_returns_a_new_value():
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0).repeat(3, 1)
    game = maxent_madg_game(x0, horizon=6)
    few = solve_game(game, x0)
    moved = x0[1:2].clone()
    moved[:, 1] += 0.3
    more = solve_game(game.select(torch.tensor([1])), moved)
    merged = few.replace_games(torch.tensor([1]), more)
    for name in ("states", "controls", "gains", "covariances", "costs", "iterations"):
        assert torch.equal(getattr(merged, name)[1], getattr(more, name)[0]), name
    assert torch.equal(merged.states[[0, 2]], few.states[[0, 2]])
    assert not torch.equal(few.states[1], more.states[0])
    with pytest.raises(InvalidValueError, match="temperature"):
        few.replace_games(torch.tensor([1]),
                          solve_game(game.select(torch.tensor([1])), x0[1:2],
                                     SolverSettings(temperature=0.5)))


def test_kernel_threads_are_scoped_to_a_block():
    outside = kernels.thread_count()
    with kernels.threads(1):
        assert kernels.thread_count() == 1
    assert kernels.thread_count() == outside


def test_parameters_that_need_gradients_take_the_differentiable_path():
    """The kernels serve no tensor that needs a gradient, private parameters included:
    the expansion and the LQ pass then run in torch, and autograd reaches the weights
    and the states; the numbers equal the compiled path's."""
    b, horizon = 2, 5
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=F64).unsqueeze(0).repeat(b, 1)
    game = maxent_madg_game(x0, horizon=horizon)
    u = 0.1 * torch.ones(b, horizon, game.control_dim, dtype=F64)
    x = game.rollout(x0, u)
    fast = solve_lq_game(expand_game(game, x, u)[0], check=False)
    w = game.params[0]["weights"].clone().requires_grad_(True)
    g = game.with_params((dict(game.params[0], weights=w), *game.params[1:]))
    lq, bad = expand_game(g, x, u)
    assert not bool(bad.any()) and lq.stage is not None and lq.stage.requires_grad
    sol = solve_lq_game(lq, check=False)
    torch.testing.assert_close(sol.a.detach(), fast.a, rtol=1e-9, atol=1e-9)
    sol.a.sum().backward()
    assert w.grad is not None and bool(torch.isfinite(w.grad).all()) and bool(w.grad.ne(0).any())
    xr = x.clone().requires_grad_(True)
    solve_lq_game(expand_game(game, xr, u)[0], check=False).P.sum().backward()
    assert xr.grad is not None and bool(torch.isfinite(xr.grad).all())
