"""The compiled LQ recursion and its adjoint (madg.solve.kernels.lq_adjoint) against
torch autograd through the reference recursion (solve_lq_autograd), in float64, and the
compiled backward of the equilibrium against the torch reference path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from madg.solve import SolverSettings
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.compiled_lq import record_lq
from madg.solve.differentiable import shift_states, solve_lq_autograd
from madg.solve.implicit import AdjointSettings, solve_game_differentiable
from madg.solve.kernels.lq_adjoint import LQAdjoint, lq_adjoint_lanes
from madg.solve.lq import LQGame


def _random_lq(rng, b=3, T=5, n=4, dims=(1, 2)):
    M, N = sum(dims), len(dims)

    def t(*s):
        return torch.as_tensor(rng.standard_normal(s))

    def spd(*s):
        a = t(*s, s[-1])
        return a @ a.mT + s[-1] * torch.eye(s[-1], dtype=torch.float64)

    H = 0.1 * t(b, T, N, M, n)
    return LQGame.trusted(
        A=torch.eye(n, dtype=torch.float64) + 0.1 * t(b, T, n, n), B=0.3 * t(b, T, n, M),
        Q=spd(b, T, N, n), l=t(b, T, N, n), R=spd(b, T, N, M), H=H, r=t(b, T, N, M),
        Q_T=spd(b, N, n), l_T=t(b, N, n), control_dims=dims,
    )


@pytest.mark.parametrize(("mu", "b", "n", "dims"),
                         [(0.0, 3, 4, (1, 2)), (0.3, 70, 4, (1, 2)), (0.0, 5, 6, (2, 3)),
                          (0.0, 1, 4, (1, 2)), (0.3, 2, 6, (2, 3))])
def test_record_and_adjoint_match_autograd(rng, mu, b, n, dims):
    """(70 games: two blocks of lanes, the last overlapping the first; 6 states and 5
    controls in two agents: a second shape; one and two games: the one-lane build.)"""
    lq = _random_lq(rng, b=b, n=n, dims=dims)
    b, T, n = lq.A.shape[:3]
    rec = record_lq(lq, torch.full((b,), mu, dtype=torch.float64))
    assert rec is not None
    C, X, V_all, ok = rec.C, rec.sol, rec.V_all, rec.ok
    assert bool(ok.all())
    owner = np.repeat(np.arange(len(lq.control_dims)), lq.control_dims).astype(np.int64)
    leaves = {k: getattr(lq, k).clone().requires_grad_(True)
              for k in ("A", "B", "Q", "l", "R", "H", "r", "Q_T", "l_T")}
    g = LQGame.trusted(control_dims=lq.control_dims, **leaves)
    ref = solve_lq_autograd(shift_states(g, torch.full((b,), mu, dtype=torch.float64)))
    torch.testing.assert_close(torch.from_numpy(X[..., :n]), ref.P.detach(), rtol=1e-10,
                               atol=1e-12)
    torch.testing.assert_close(torch.from_numpy(X[..., n]), ref.a.detach(), rtol=1e-10,
                               atol=1e-12)
    dP, da = rng.standard_normal(X[..., :n].shape), rng.standard_normal(X[..., n].shape)
    loss = (ref.P * torch.as_tensor(dP)).sum() + (ref.a * torch.as_tensor(da)).sum()
    want = dict(zip(leaves, torch.autograd.grad(loss, list(leaves.values())), strict=True))
    adj = lq_adjoint_lanes(lq.A.numpy(), lq.B.numpy(), C, owner, V_all, X,
                           np.concatenate([dP, da[..., None]], -1))
    got = {k: torch.from_numpy(v) for k, v in adj.items()}
    for k in leaves:
        # autograd gives the gradient of the matrices as used (Q symmetric: compare the
        # symmetric parts, which are all a symmetric perturbation sees)
        w, h = want[k], got[k]
        if k in ("Q", "R", "Q_T"):
            w, h = 0.5 * (w + w.mT), 0.5 * (h + h.mT)
        torch.testing.assert_close(h, w, rtol=1e-9, atol=1e-10, msg=k)


def test_one_lane_adjoint_equals_the_blocked_one(rng):
    # One or two games take the one-lane build of the adjoint: each game's adjoints must
    # be bitwise those it gets in a block of five.
    lq = _random_lq(rng, b=5, n=6, dims=(2, 3))
    rec = record_lq(lq, torch.zeros(5, dtype=torch.float64))
    assert rec is not None
    C, X, V_all = rec.C, rec.sol, rec.V_all
    owner = np.repeat(np.arange(2), (2, 3)).astype(np.int64)
    seeds = rng.standard_normal(X.shape)
    block = lq_adjoint_lanes(lq.A.numpy(), lq.B.numpy(), C, owner, V_all, X, seeds)
    for games in ([3], [1, 4]):
        g = np.array(games)
        alone = lq_adjoint_lanes(
            np.ascontiguousarray(lq.A.numpy()[g]), np.ascontiguousarray(lq.B.numpy()[g]),
            np.ascontiguousarray(C[..., g]), owner, np.ascontiguousarray(V_all[:, g]),
            np.ascontiguousarray(X[g]), np.ascontiguousarray(seeds[g]))
        for k, v in alone.items():
            assert np.array_equal(v, block[k][g]), (games, k)


def test_compiled_backward_matches_the_torch_reference():
    game, x0 = crossing_benchmark_game(batch=4, horizon=20, seed=2)
    s = SolverSettings(tolerance=1e-10, max_iterations=200)
    grads = {}
    for compiled in (True, False):
        w = game.params[0]["weights"].clone().requires_grad_(True)
        goal = game.params[1]["reference"].clone().requires_grad_(True)
        x = x0.clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w},
                              {**game.params[1], "reference": goal}])
        sol = solve_game_differentiable(
            g, x, s, adjoint=AdjointSettings(iterations=30, policies=False, compiled=compiled))
        torch.manual_seed(0)
        loss = (sol.states * torch.randn_like(sol.states)).sum() + \
            (sol.controls * torch.randn_like(sol.controls)).sum()
        grads[compiled] = torch.autograd.grad(loss, [w, goal, x])
    for a, b in zip(grads[True], grads[False], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("masked", [True, False])
def test_moving_entries_include_jacobian_entries_zero_at_the_nominal(monkeypatch, masked):
    """At rest with heading 0 the unicycle's Jacobian entries s = sin(theta) dt, -v s and
    v c are exactly zero in every game and step, yet move with the nominal: the LQ
    adjoint must still form their adjoints (else their gradients would be dropped)."""
    from madg.solve import compiled_adjoint
    from madg.solve.compiled_adjoint import _moving
    from madg.solve.differentiable import differentiable_expansion

    # masked: the cost blocks' masks from a moved nominal (as from 64 games); else whole
    monkeypatch.setattr(compiled_adjoint, "MASKED_COSTS_FROM", 1 if masked else 10**9)

    game, x0 = crossing_benchmark_game(batch=3, horizon=4)
    b, n = x0.shape
    x = torch.zeros(b, 5, n, dtype=torch.float64, requires_grad=True)
    u = torch.zeros(b, 4, game.control_dim, dtype=torch.float64)
    lq, _ = differentiable_expansion(game, x, u)
    at_nominal = (lq.A.detach() != 0).flatten(0, 1).any(0)
    (mask_a, mask_b), wanted = _moving(game, lq, x.detach(), u, SolverSettings())
    for r, c in ((1, 2), (0, 3), (1, 3), (5, 6), (4, 7), (5, 7)):
        assert not bool(at_nominal[r, c]) and bool(mask_a[r, c]), (r, c)
    assert bool(torch.from_numpy(mask_a)[at_nominal].all())
    assert not mask_b.any()  # B is constant: nothing in the graph
    # the cost blocks: every entry in the graph and nonzero at the nominal is wanted; a
    # block outside the graph (R, r: constant in the states; H: no state-control terms)
    # is not
    for k in ("Q", "l", "R", "H", "r", "Q_T", "l_T"):
        v = getattr(lq, k)
        lead = 1 if k in ("Q_T", "l_T") else 2
        nz = (v.detach() != 0).flatten(0, lead - 1).any(0)
        assert wanted[k].shape == tuple(nz.shape), k
        if v.requires_grad:
            assert bool(torch.from_numpy(wanted[k])[nz].all()), k
        else:
            assert not wanted[k].any(), k
    assert wanted["Q"].any() and wanted["l"].any() and not wanted["R"].any()
    # at rest the two agents' proximity terms are zero (they are apart): only the masked
    # path leaves their coupling out
    assert bool(wanted["Q"].all()) != masked


def test_masked_adjoint_writes_only_the_wanted_entries(rng):
    # entries outside the masks come back zero, those inside as without masks
    lq = _random_lq(rng, b=5, n=6, dims=(2, 3))
    rec = record_lq(lq, torch.zeros(5, dtype=torch.float64))
    assert rec is not None
    C, X, V_all = rec.C, rec.sol, rec.V_all
    owner = np.repeat(np.arange(2), (2, 3)).astype(np.int64)
    seeds = rng.standard_normal(X.shape)
    full = {k: v.copy() for k, v in LQAdjoint(lq.A.numpy(), lq.B.numpy(), C, owner, V_all,
                                              X)(seeds).items()}
    shapes = {"Q": (2, 6, 6), "l": (2, 6), "R": (2, 5, 5), "H": (2, 5, 6), "r": (2, 5),
              "Q_T": (2, 6, 6), "l_T": (2, 6)}
    wanted = {k: rng.random(sh) < 0.5 for k, sh in shapes.items()}
    got = LQAdjoint(lq.A.numpy(), lq.B.numpy(), C, owner, V_all, X, wanted=wanted)(seeds)
    for k, m in wanted.items():
        lead = 1 if k in ("Q_T", "l_T") else 2
        sel = (slice(None),) * lead
        np.testing.assert_array_equal(got[k][sel + (m,)], full[k][sel + (m,)], err_msg=k)
        assert not got[k][sel + (~m,)].any(), k
        assert full[k][sel + (~m,)].any(), k  # the negative control


def test_the_masked_cost_adjoints_give_the_whole_gradient(monkeypatch):
    # from 64 games only the cost entries in the masks are written: the gradient must be
    # the one with every entry written
    from madg.solve import compiled_adjoint

    game, x0 = crossing_benchmark_game(batch=70, horizon=15, seed=4)
    s = SolverSettings(tolerance=1e-10, max_iterations=200)
    adj = AdjointSettings(tolerance=1e-12, iterations=100, policies=False)
    out = {}
    for start in (64, 10**9):
        monkeypatch.setattr(compiled_adjoint, "MASKED_COSTS_FROM", start)
        w = game.params[0]["weights"].clone().requires_grad_(True)
        goal = game.params[1]["reference"].clone().requires_grad_(True)
        x = x0.clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w},
                              {**game.params[1], "reference": goal}])
        sol = solve_game_differentiable(g, x, s, adjoint=adj)
        out[start] = torch.autograd.grad((sol.states[..., :2] ** 2).sum(), [w, goal, x])
    for a, b in zip(out[64], out[10**9], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
