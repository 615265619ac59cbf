"""The adjoint of the implicit gradient by batched GMRES (madg.solve.krylov): against
dense solves, against the fixed-point (Neumann) adjoint run to convergence, against
central finite differences of the converged solver (float64, tolerance 1e-10), and on a
game whose Neumann series converges slowly (spectral radius of dF/dz near 1)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from gradient_cases import (
    TIGHT,
    check_directional,
    crossing,
    loss,
    mlp_cost_game,
    nav,
    random_weights,
)

from madg.errors import MadgError
from madg.solve import solve_game
from madg.solve.implicit import AdjointSettings, AdjointStats, solve_game_differentiable
from madg.solve.krylov import batched_gmres

GMRES = AdjointSettings(method="gmres", tolerance=1e-12, iterations=200, policies=False)
NEUMANN = AdjointSettings(method="fixed_point", tolerance=1e-14, iterations=3000,
                          policies=False)


@pytest.mark.parametrize("restart", [60, 12])
def test_batched_gmres_solves_each_system_to_its_tolerance(restart):
    g = torch.Generator().manual_seed(0)
    b, d = 6, 30
    scale = torch.linspace(0.1, 0.9, b, dtype=torch.float64)[:, None, None]
    A = torch.eye(d, dtype=torch.float64) + scale * torch.randn(
        b, d, d, generator=g, dtype=torch.float64) / d**0.5
    rhs = torch.randn(b, d, generator=g, dtype=torch.float64)
    rhs[2] = 0.0  # a zero right-hand side needs no product and gives x = 0
    out = batched_gmres(lambda v: (A @ v[..., None])[..., 0], rhs,
                        1e-11 * rhs.norm(dim=1), 400, restart)
    exact = torch.linalg.solve(A, rhs)
    assert bool(out.converged.all())
    torch.testing.assert_close(out.solution, exact, rtol=1e-8, atol=1e-9)
    true_res = (rhs - (A @ out.solution[..., None])[..., 0]).norm(dim=1)
    assert bool((true_res <= 1e-10 * rhs.norm(dim=1).clamp(min=1e-300) + 1e-14).all())
    assert int(out.products_per_system[2]) == 0
    # easier systems stop earlier: each system has its own Krylov solve
    assert int(out.products_per_system[0]) < int(out.products_per_system[-1])
    assert out.products == int(out.products_per_system.max())


@pytest.mark.parametrize("restart", [60, 4])
def test_gmres_payload_is_the_payload_of_the_solution(restart):
    # A payload linear and row-wise in v (here v -> v C_b and v -> (v . c_b)) combined
    # over the basis vectors must equal the payload of the solution itself, also across
    # restarts; a system stopped early keeps its own.
    g = torch.Generator().manual_seed(1)
    b, d = 5, 12
    A = torch.eye(d, dtype=torch.float64) + 0.5 * torch.randn(
        b, d, d, generator=g, dtype=torch.float64) / d**0.5
    Cm = torch.randn(b, d, 3, generator=g, dtype=torch.float64)
    c = torch.randn(b, d, generator=g, dtype=torch.float64)
    rhs = torch.randn(b, d, generator=g, dtype=torch.float64)
    rhs[3] = 0.0

    def mv(v):
        return (A @ v[..., None])[..., 0], [(v[:, None] @ Cm)[:, 0], (v * c).sum(1)]

    out = batched_gmres(mv, rhs, 1e-12 * rhs.norm(dim=1), 200, restart, payload=True)
    assert bool(out.converged.all())
    torch.testing.assert_close(out.payload[0], (out.solution[:, None] @ Cm)[:, 0],
                               rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.payload[1], (out.solution * c).sum(1), rtol=1e-10,
                               atol=1e-12)
    assert float(out.payload[0][3].abs().max()) == 0.0
    # the negative control: the payload is not the right-hand side's
    assert not torch.allclose(out.payload[1], (rhs * c).sum(1))


def test_per_game_parameters_skip_the_last_product_with_the_same_gradient(monkeypatch):
    # x0 (a row per game), the first agent's weights (one row for all games: expanded
    # to a row per game for the products) and the second agent's goals (a row per game):
    # GMRES keeps each product's pull-back to them, and the gradient is the one of the
    # path that pulls delta back in one more product.
    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.compiled_adjoint import _CompiledAdjoint

    game, x0 = crossing_benchmark_game(batch=6, horizon=25, seed=3)
    settings = dataclasses.replace(TIGHT, max_iterations=300)
    adjoint = AdjointSettings(tolerance=1e-12, iterations=100, policies=False)

    def grads(per_game):
        monkeypatch.setattr(_CompiledAdjoint, "_per_game", lambda self: per_game)
        w = game.params[0]["weights"].clone().requires_grad_(True)
        ref = game.params[1]["reference"].clone().requires_grad_(True)
        x = x0.clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w},
                              {**game.params[1], "reference": ref}])
        stats: list[AdjointStats] = []
        sol = solve_game_differentiable(g, x, settings, adjoint=adjoint, stats=stats)
        assert bool(sol.converged.all())
        out = torch.autograd.grad((sol.states[..., :2] ** 2).sum(), [w, x, ref])
        return out, stats[0].products

    fast, p_fast = grads(True)
    slow, p_slow = grads(False)
    assert p_fast == p_slow - 1
    assert fast[0].shape == (1, 3)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert float(fast[0].abs().max()) > 0 and float(fast[2].abs().max()) > 0


def test_the_per_game_test_sees_shared_tensors():
    # a tensor of a cost (shared by every game) rules the payload out; private
    # parameters and x0 alone allow it
    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.compiled_adjoint import _CompiledAdjoint
    from madg.solve.implicit import _thetas

    game, x0 = crossing_benchmark_game(batch=3, horizon=10, seed=0)
    w = game.params[0]["weights"].clone().requires_grad_(True)
    g = game.with_params([{**game.params[0], "weights": w}, *game.params[1:]])
    sol = solve_game(g, x0)
    x = x0.clone().requires_grad_(True)
    eng = _CompiledAdjoint(g, sol, x, _thetas(g, x), TIGHT, GMRES)
    eng._setup()
    assert eng._per_game()
    mlp, _, mx0 = mlp_cost_game(0, 3)
    msol = solve_game(mlp, mx0)
    meng = _CompiledAdjoint(mlp, msol, mx0, _thetas(mlp, mx0), TIGHT, GMRES)
    meng._setup()
    assert meng.thetas and not meng._per_game()


def test_batched_gmres_flags_a_system_whose_products_are_not_finite():
    b, d = 3, 5
    A = torch.eye(d, dtype=torch.float64).repeat(b, 1, 1) * 2.0
    rhs = torch.ones(b, d, dtype=torch.float64)

    def mv(v):
        out = (A @ v[..., None])[..., 0]
        out[1] = float("nan")
        return out

    res = batched_gmres(mv, rhs, 1e-12 * rhs.norm(dim=1), 20)
    assert res.finite.tolist() == [True, False, True]
    assert res.converged.tolist() == [True, False, True]
    torch.testing.assert_close(res.solution[0], rhs[0] / 2)
    assert bool(torch.isfinite(res.solution).all())


def _grad(game_of, theta, x0, settings, adjoint, cx, cu, stats=None, warm=None):
    th = theta.detach().clone().requires_grad_(True)
    sol = solve_game_differentiable(game_of(th), x0, settings, warm_start=warm,
                                    adjoint=adjoint, stats=stats)
    (g,) = torch.autograd.grad(loss(sol, cx, cu), th)
    return g


@pytest.mark.parametrize("compiled", [True, False])
def test_gmres_adjoint_matches_the_converged_fixed_point_and_finite_differences(compiled):
    goals, w, x0, T = crossing(b=3, T=20)
    with torch.no_grad():
        sol = solve_game(nav(goals, w, T), x0, TIGHT)
    assert bool(sol.converged.all())
    cx, cu = random_weights(sol)

    def game_of(wt):
        return nav(goals, wt, T)

    kw = {"compiled": compiled}
    st_k: list[AdjointStats] = []
    st_n: list[AdjointStats] = []
    g_k = _grad(game_of, w, x0, TIGHT, dataclasses.replace(GMRES, **kw), cx, cu, st_k)
    g_n = _grad(game_of, w, x0, TIGHT, dataclasses.replace(NEUMANN, **kw), cx, cu, st_n)
    assert bool(st_k[0].converged.all()) and bool(st_n[0].converged.all())
    assert st_k[0].products < st_n[0].products
    torch.testing.assert_close(g_k, g_n, rtol=1e-9, atol=1e-10)
    if compiled:  # the finite differences of the converged solver (default adjoint)
        def f(wt):
            return loss(solve_game(game_of(wt), x0, TIGHT), cx, cu)

        torch.manual_seed(2)
        check_directional(f, w, torch.randn_like(w))


def test_gmres_adjoint_on_a_random_nonlinear_game():
    # (seed 5 gives a game whose eigenvalue-clip convexification makes the gradient differ
    # from finite differences by 4e-4 in both adjoints alike; without convexify it agrees)
    game, _, x0 = mlp_cost_game(6, 3)
    with torch.no_grad():
        sol = solve_game(game, x0, TIGHT)
    assert bool(sol.converged.all())
    cx, cu = random_weights(sol)

    grads = []
    for adj in (GMRES, NEUMANN):
        x = x0.clone().requires_grad_(True)
        s = solve_game_differentiable(game, x, TIGHT, adjoint=adj)
        (g,) = torch.autograd.grad(loss(s, cx, cu), x)
        grads.append(g)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-10)

    def f(x):
        return loss(solve_game(game, x, TIGHT), cx, cu)

    check_directional(f, x0, torch.randn_like(x0))


def test_gmres_solves_a_slowly_contracting_adjoint_in_few_products():
    """A large control regularization (a proximal term on the control step) makes the iLQ
    step contract slowly: the Neumann series is far from converged after 30 products,
    GMRES reaches 1e-10 in under 40 and gives the converged series' gradient."""
    slow = dataclasses.replace(TIGHT, control_regularization=10.0, max_iterations=3000,
                               tolerance=1e-12)
    goals, w, x0, T = crossing(b=2, T=15)
    with torch.no_grad():
        sol = solve_game(nav(goals, w, T), x0, slow)
    assert bool(sol.converged.all()) and int(sol.iterations.min()) > 50  # slow forward too
    cx, cu = random_weights(sol)

    def game_of(wt):
        return nav(goals, wt, T)

    st30: list[AdjointStats] = []
    stk: list[AdjointStats] = []
    stn: list[AdjointStats] = []
    few = AdjointSettings(method="fixed_point", tolerance=1e-10, iterations=30, policies=False)
    g30 = _grad(game_of, w, x0, slow, few, cx, cu, st30, warm=sol)
    g_k = _grad(game_of, w, x0, slow, dataclasses.replace(GMRES, tolerance=1e-10), cx, cu,
                stk, warm=sol)
    g_n = _grad(game_of, w, x0, slow, NEUMANN, cx, cu, stn, warm=sol)
    assert float(st30[0].residual.max()) > 1e-3  # the series has not converged
    assert bool(stk[0].converged.all()) and stk[0].products <= 40
    assert bool(stn[0].converged.all()) and stn[0].products > 100
    torch.testing.assert_close(g_k, g_n, rtol=1e-7, atol=1e-9)
    err30 = float((g30 - g_n).norm() / g_n.norm())
    err_k = float((g_k - g_n).norm() / g_n.norm())
    assert err_k < 1e-3 * err30

    def f(wt):
        return loss(solve_game(game_of(wt), x0, slow, warm_start=sol), cx, cu)

    torch.manual_seed(4)
    d = torch.randn_like(w)
    auto = float((g_k * d).sum())
    h = 1e-5
    with torch.no_grad():
        fd = float((f(w + h * d) - f(w - h * d)) / (2 * h))
    assert abs(auto - fd) <= 1e-4 * max(abs(fd), 1e-3), (auto, fd)


def test_adjoint_settings_reject_bad_values():
    with pytest.raises(MadgError, match="method"):
        AdjointSettings(method="cg")
    with pytest.raises(MadgError, match="iterations"):
        AdjointSettings(iterations=-1)
    with pytest.raises(MadgError, match="tolerance"):
        AdjointSettings(tolerance=float("nan"))


def test_default_adjoint_tolerance_follows_the_solver_tolerance():
    from madg.solve import SolverSettings

    assert AdjointSettings().resolved(SolverSettings(tolerance=1e-3)).tolerance == \
        pytest.approx(1e-3)
    assert AdjointSettings().resolved(SolverSettings(tolerance=1e-14)).tolerance == 1e-12
    fixed = AdjointSettings(tolerance=1e-9)
    assert fixed.resolved(SolverSettings(tolerance=1e-3)) is fixed


def test_default_adjoint_is_as_accurate_as_a_tight_one_at_the_solver_tolerance():
    """At the default solver tolerance the equilibrium is only 1e-3 from its fixed point,
    so its gradient is that far from the exact one whatever the adjoint: the default
    adjoint (at the solver's tolerance) matches a 1e-10 adjoint's error against the
    exact gradient in fewer products; the one-step gradient (no adjoint) is measurably
    worse, the negative control."""
    from madg.solve import SolverSettings
    from madg.solve.benchmark import crossing_benchmark_game

    game, x0 = crossing_benchmark_game(batch=12, seed=3)

    def grad(settings, adjoint, stats=None):
        w = game.params[0]["weights"].clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w}, *game.params[1:]])
        solve_game_differentiable(g, x0, settings, adjoint=adjoint,
                                  stats=stats).states.sum().backward()
        return w.grad

    exact = grad(TIGHT, GMRES)
    loose = SolverSettings()
    s_def: list[AdjointStats] = []
    s_tight: list[AdjointStats] = []
    g_def = grad(loose, AdjointSettings(policies=False), s_def)
    g_tight = grad(loose, dataclasses.replace(GMRES, tolerance=1e-10, iterations=30), s_tight)
    g_one = grad(loose, AdjointSettings(iterations=0, policies=False))

    def err(v):
        return float((v - exact).norm() / exact.norm())

    assert err(g_def) <= 1.1 * err(g_tight) + 1e-6, (err(g_def), err(g_tight))
    assert s_def[0].products < s_tight[0].products
    assert err(g_one) > 3.0 * err(g_tight), (err(g_one), err(g_tight))
