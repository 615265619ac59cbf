"""Invariances: a batch of games equals the same games solved one by one (different x0
and private parameters); the same seed gives the same simulated numbers."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from madg.game.library import MAXENT_MADG_WEIGHTS, MAXENT_MADG_X0, maxent_madg_game, navigation_game
from madg.solve import SolverSettings, simulate, simulate_receding, solve_game

F64 = torch.float64


def _assert_same_solution(batched, single, b, atol=1e-9):
    for f in fields(batched):
        v = getattr(batched, f.name)
        if not isinstance(v, torch.Tensor):
            assert v == getattr(single, f.name)
            continue
        w = getattr(single, f.name)[0]
        if v.dtype == torch.bool or v.dtype == torch.long:
            assert bool((v[b] == w).all()), f.name
        else:
            torch.testing.assert_close(v[b], w, rtol=1e-9, atol=atol, msg=f.name)


def _crossing_batch(B=3, horizon=12):
    gen = torch.Generator().manual_seed(0)
    base = torch.tensor(MAXENT_MADG_X0[2], dtype=F64)
    x0 = base + 0.3 * torch.randn(B, 8, generator=gen, dtype=F64)
    w = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=F64)
    weights = w * (1.0 + 0.5 * torch.rand(B, 2, 3, generator=gen, dtype=F64))
    return x0, weights, horizon


def test_batch_equals_one_by_one_maxent_madg():
    x0, weights, T = _crossing_batch()
    settings = SolverSettings(temperature=1.0, tolerance=1e-8)
    batched = solve_game(maxent_madg_game(x0, weights, horizon=T), x0, settings)
    assert batched.batch_size == 3
    for b in range(3):
        single = solve_game(
            maxent_madg_game(x0[b : b + 1], weights[b : b + 1], horizon=T), x0[b : b + 1], settings
        )
        _assert_same_solution(batched, single, b)
    # Negative control: the games really differ.
    assert (batched.gains[0] - batched.gains[1]).abs().max() > 1e-3


def test_batch_equals_one_by_one_navigation_with_stalls():
    """Games that converge and games that stall stop independently."""
    gen = torch.Generator().manual_seed(1)
    B = 3
    goals = torch.tensor([[5.0, 0.0], [0.0, 5.0]], dtype=F64) + 0.5 * torch.randn(
        B, 2, 2, generator=gen, dtype=F64
    )
    weights = torch.tensor([[[1.0, 0.0, 0.0]] * 2, [[1.0, 1.0, 0.0]] * 2, [[1.0, 1.0, 0.1]] * 2],
                           dtype=F64)
    x0 = torch.tensor([[-5.0, 0.0, 0, 0, 0, -5.0, 0, 0]], dtype=F64).expand(B, -1).clone()
    x0[:, :2] += 0.2 * torch.randn(B, 2, generator=gen, dtype=F64)
    settings = SolverSettings(temperature=1.0, max_iterations=6)
    game = navigation_game(goals, weights, horizon=6, dt=0.5, control_effort=0.5)
    batched = solve_game(game, x0, settings)
    for b in range(B):
        one = navigation_game(goals[b : b + 1], weights[b : b + 1], horizon=6, dt=0.5,
                              control_effort=0.5)
        _assert_same_solution(batched, solve_game(one, x0[b : b + 1], settings), b)
    # select() gives the same sub-game.
    sub = game.select(torch.tensor([2]))
    _assert_same_solution(batched, solve_game(sub, x0[2:], settings), 2)
    # The batch mixes outcomes (else "stop independently" would be untested).
    assert len(set(batched.converged.tolist())) == 2


def test_shared_params_with_a_batch_of_initial_states():
    """Params of batch 1 are shared by every x0 of the batch."""
    x0, _, T = _crossing_batch(B=2, horizon=8)
    settings = SolverSettings(tolerance=1e-8)
    shared = maxent_madg_game(x0[:1], horizon=T)  # one reference, one set of weights
    batched = solve_game(shared, x0, settings)
    assert batched.batch_size == 2
    for b in range(2):
        _assert_same_solution(batched, solve_game(shared, x0[b : b + 1], settings), b)


def test_solution_select_matches():
    x0, weights, T = _crossing_batch(B=2, horizon=8)
    sol = solve_game(maxent_madg_game(x0, weights, horizon=T), x0)
    part = sol.select(torch.tensor([1]))
    _assert_same_solution(sol, part, 1, atol=0)


@pytest.mark.parametrize("kind", ["ece", "isotropic"])
def test_simulate_same_seed_same_numbers(kind):
    x0, weights, T = _crossing_batch(B=2, horizon=8)
    game = maxent_madg_game(x0, weights, horizon=T)
    sol = solve_game(game, x0)
    kw = {"control_noise": 0.3} if kind == "isotropic" else {}
    kw["process_noise"] = 0.01

    def run(seed):
        return simulate(game, sol, generator=torch.Generator().manual_seed(seed), **kw)

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a.states, b.states) and torch.equal(a.controls, b.controls)
    assert (a.controls - c.controls).abs().max() > 1e-3  # a different seed differs


def test_simulate_receding_same_seed_same_numbers():
    x0, weights, _ = _crossing_batch(B=2, horizon=8)
    game = maxent_madg_game(x0, weights, horizon=8)
    settings = SolverSettings(max_iterations=10)

    def run(seed):
        return simulate_receding(game, x0, steps=3, window=4, settings=settings,
                                 generator=torch.Generator().manual_seed(seed))

    a, b, c = run(3), run(3), run(4)
    assert a.states.shape == (2, 4, 8) and a.controls.shape == (2, 3, 4)
    assert torch.equal(a.states, b.states) and torch.equal(a.controls, b.controls)
    assert (a.controls - c.controls).abs().max() > 1e-3
