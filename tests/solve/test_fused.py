"""The fused candidate evaluation (one compiled call: rollout, expansion, LQ pass,
residual) against the separate kernels it replaces in the solver.

It does the same arithmetic in the same order, so the numbers must be equal, not just
close: the solver's line-search decisions compare residuals, and the generated data
sets must not move."""

from __future__ import annotations

import pytest
import torch

from madg.solve import kernels, solve_game
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.expand import expand_and_solve
from madg.solve.ilq import rollout
from madg.solve.kernels import kernel_available
from madg.solve.solution import SolverSettings

pytestmark = pytest.mark.skipif(not kernel_available(), reason="numba kernel unavailable")


def _plan(game, x0, settings: SolverSettings) -> kernels.FusedPlan:
    plan = kernels.FusedPlan.build(
        game, x0, settings.convexify, settings.control_regularization,
        settings.divergence_threshold, settings.max_regularization_increases,
    )
    assert plan is not None
    return plan


@pytest.mark.parametrize("agents", [2, 3])
def test_fused_candidates_equal_the_separate_kernels(agents: int) -> None:
    settings = SolverSettings(max_iterations=4)
    game, x0 = crossing_benchmark_game(agents, 7, horizon=12, seed=3)
    sol = solve_game(game, x0, settings)  # a nominal with nonzero gains
    xbar, ubar = sol.states.contiguous(), sol.controls.contiguous()
    P = sol.gains.contiguous()
    a = -(sol.offsets + (P @ xbar[:, :-1].unsqueeze(-1)).squeeze(-1))
    Pa = torch.cat([P, a.unsqueeze(-1)], dim=-1).contiguous()
    # Candidates of repeated games, several step sizes (one that diverges) and shifts.
    idx = torch.tensor([0, 0, 1, 2, 3, 4, 5, 6, 6, 2])
    alpha = torch.tensor([1.0, 0.5, 0.25, 2.0, 1.0, 1e9, 0.125, 1.0, 0.0, 1.0],
                         dtype=torch.float64)
    mu = torch.tensor([0.0, 0.0, 1e-3, 0.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0],
                      dtype=torch.float64)
    fused = _plan(game, x0, settings).evaluate(xbar, ubar, Pa, idx, alpha, mu)
    sub = game.select(idx)
    xc, uc = rollout(sub, x0, xbar, ubar, Pa[..., :-1], Pa[..., -1], alpha, index=idx)
    ref, res, mu_ref = expand_and_solve(sub, xc, uc, mu, settings)
    assert torch.equal(fused.x, xc) and torch.equal(fused.u, uc)
    assert torch.equal(fused.residual, res)
    assert torch.isinf(fused.residual[5])  # the diverged rollout is rejected
    good = torch.isfinite(res)
    assert int(good.sum()) == 9
    assert torch.equal(fused.mu, mu_ref)
    for name in ("P", "a", "Z", "zeta", "own_hessian"):
        assert torch.equal(getattr(fused, name)[good], getattr(ref, name)[good]), name


def test_fused_first_iterate_rolls_out_a_warm_start() -> None:
    # The solver's first iterate from a warm start is one fused call of step 0: the given
    # controls rolled out open loop (zero gains), or a solution's feedback policy.
    settings = SolverSettings()
    game, x0 = crossing_benchmark_game(2, 3, horizon=10, seed=1)
    u = 0.1 * torch.randn(3, 10, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    plan = _plan(game, x0, settings)
    zeros = x0.new_zeros(3, 10, 4, 9)
    fused = plan.evaluate(x0.new_zeros(3, 11, 8), u, zeros, torch.arange(3), x0.new_zeros(3),
                          x0.new_zeros(3))
    assert torch.equal(fused.u, u)
    # torch's unicycle step and the kernel's may differ in the last bit
    torch.testing.assert_close(fused.x, game.rollout(x0, u), rtol=0, atol=1e-14)
    ref, res, _ = expand_and_solve(game, fused.x, u, x0.new_zeros(3), settings)
    assert torch.equal(fused.residual, res)
    assert torch.equal(fused.P, ref.P) and torch.equal(fused.Z, ref.Z)
    ws = solve_game(game, x0, SolverSettings(max_iterations=3))
    x1 = x0 + 0.05
    Pa = torch.cat([ws.gains, ws.gains.new_zeros(3, 10, 4, 1)], dim=-1)
    policy = _plan(game, x1, settings).evaluate(ws.states, ws.controls, Pa, torch.arange(3),
                                                x0.new_zeros(3), x0.new_zeros(3))
    xr, ur = rollout(game, x1, ws.states, ws.controls, ws.gains, ws.controls.new_zeros(3, 10, 4),
                     x0.new_zeros(3))
    assert torch.equal(policy.x, xr) and torch.equal(policy.u, ur)


def test_solve_game_is_the_same_without_the_fused_path(monkeypatch: pytest.MonkeyPatch) -> None:
    game, x0 = crossing_benchmark_game(2, 20, horizon=30, seed=2)
    fast = solve_game(game, x0)
    with monkeypatch.context() as m:
        m.setattr(kernels.FusedPlan, "build", staticmethod(lambda *a, **k: None))
        ref = solve_game(game, x0)
    assert torch.equal(fast.iterations, ref.iterations)
    assert torch.equal(fast.converged, ref.converged)
    for name in ("states", "controls", "gains", "offsets", "value_matrices", "residual"):
        assert torch.equal(getattr(fast, name), getattr(ref, name)), name


@pytest.mark.parametrize("agents", [2, 3])
def test_fused_parallel_build_equals_the_serial_one(agents: int) -> None:
    # 70 games: two blocks of 64 (the second overlapping the first); from three agents
    # the parallel build splits the rounds of few candidates into one narrower block per
    # thread, which must not change a lane's numbers either.
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:  # type: ignore[attr-defined]
        pytest.skip("numba has one thread")
    game, x0 = crossing_benchmark_game(agents, 70, horizon=20, seed=4)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        serial = solve_game(game, x0)
        torch.set_num_threads(2)
        parallel = solve_game(game, x0)
    finally:
        torch.set_num_threads(before)
    for name in ("states", "controls", "gains", "covariances", "residual", "iterations"):
        assert torch.equal(getattr(serial, name), getattr(parallel, name)), name


@pytest.mark.parametrize("agents", [2, 3])
def test_one_lane_build_equals_the_blocked_one(
    agents: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The one-lane build (the lane loops' trip count a compile-time 1) must give every
    # candidate the numbers of the blocked build, bit for bit, diverged and shifted
    # candidates included.
    from madg.solve.kernels import fused as fused_module

    settings = SolverSettings(max_iterations=4)
    game, x0 = crossing_benchmark_game(agents, 5, horizon=12, seed=5)
    sol = solve_game(game, x0, settings)
    P = sol.gains.contiguous()
    a = -(sol.offsets + (P @ sol.states[:, :-1].unsqueeze(-1)).squeeze(-1))
    Pa = torch.cat([P, a.unsqueeze(-1)], dim=-1).contiguous()
    idx = torch.tensor([0, 1, 1, 2, 3, 4])
    alpha = torch.tensor([1.0, 0.5, 1e9, 0.25, 1.0, 0.0], dtype=torch.float64)
    mu = torch.tensor([0.0, 1e-3, 0.0, 0.0, 0.5, 0.0], dtype=torch.float64)
    plan = _plan(game, x0, settings)
    args = (sol.states.contiguous(), sol.controls.contiguous(), Pa, idx, alpha, mu)
    monkeypatch.setattr(fused_module, "ONE_LANE_CANDIDATES", 0)
    blocked = plan.evaluate(*args)
    monkeypatch.setattr(fused_module, "ONE_LANE_CANDIDATES", 100)
    one = plan.evaluate(*args)
    assert torch.isinf(one.residual[2]) and int(torch.isfinite(one.residual).sum()) == 5
    for name in ("x", "u", "Pa", "own_hessian", "V0", "residual", "residual_l2", "mu"):
        assert torch.equal(getattr(one, name), getattr(blocked, name)), name


def test_a_game_solved_alone_equals_it_solved_in_a_batch() -> None:
    # Alone, a game's candidates take the one-lane build; in a batch, blocks of games.
    game, x0 = crossing_benchmark_game(2, 6, horizon=30, seed=6)
    batch = solve_game(game, x0)
    alone = solve_game(game.select(torch.tensor([4])), x0[4:5])
    assert bool(alone.converged.all())
    for name in ("states", "controls", "gains", "covariances", "residual", "iterations"):
        assert torch.equal(getattr(alone, name)[0], getattr(batch, name)[4]), name
