"""The batched BFGS of the inverse games: exact minimisers of random convex quadratics,
the Rosenbrock valley, games independent of their batch, frozen coordinates."""

from __future__ import annotations

import torch

from madg.inverse.optim import bfgs_iteration, bfgs_reevaluate, bfgs_start


def _quadratics(B: int, P: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, P, P, generator=g, dtype=torch.float64)
    H = A @ A.transpose(-1, -2) + 0.1 * torch.eye(P, dtype=torch.float64)
    b = torch.randn(B, P, generator=g, dtype=torch.float64)

    def fun(x):
        Hx = (H @ x.unsqueeze(-1)).squeeze(-1)
        return 0.5 * (x * Hx).sum(-1) - (b * x).sum(-1), Hx - b, torch.ones(
            x.shape[0], dtype=torch.bool)

    return fun, torch.linalg.solve(H, b.unsqueeze(-1)).squeeze(-1)


def _run(fun, x, iters, **kw):
    s = bfgs_start(fun, x, kw.pop("mask", None))
    for _ in range(iters):
        s = bfgs_iteration(fun, s, **kw)
    return s


def test_bfgs_minimises_random_quadratics_and_games_are_independent():
    fun, xstar = _quadratics(6, 5, 0)
    s = _run(fun, torch.zeros(6, 5, dtype=torch.float64), 150, max_step=10.0)
    assert torch.allclose(s.x, xstar, atol=1e-6)
    # One game alone takes the same path as in the batch.
    def one(x):
        f, g, ok = fun(x.expand(6, -1))
        return f[2:3], g[2:3], ok[2:3]
    alone = _run(one, torch.zeros(1, 5, dtype=torch.float64), 40, max_step=10.0)
    batch = _run(fun, torch.zeros(6, 5, dtype=torch.float64), 40, max_step=10.0)
    assert torch.allclose(alone.x[0], batch.x[2], atol=1e-12)
    # Re-evaluation after a change of the objective keeps the point and the estimate.
    again = bfgs_reevaluate(fun, batch)
    assert torch.equal(again.x, batch.x) and torch.equal(again.H, batch.H)


def test_bfgs_rosenbrock_and_frozen_coordinates():
    def rosen(x):
        a, b = x[:, 0], x[:, 1]
        f = (1 - a) ** 2 + 100 * (b - a * a) ** 2
        g = torch.stack([-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)], -1)
        return f, g, torch.ones(x.shape[0], dtype=torch.bool)

    x0 = torch.tensor([[-1.2, 1.0], [0.5, -0.5]], dtype=torch.float64)
    s = _run(rosen, x0, 300, max_step=0.5)
    assert torch.allclose(s.x, torch.ones(2, 2, dtype=torch.float64), atol=1e-5)
    # A masked coordinate never moves; the other reaches its conditional minimum.
    s = _run(rosen, x0, 100, max_step=0.5, mask=torch.tensor([False, True]))
    assert torch.equal(s.x[:, 0], x0[:, 0])
    assert torch.allclose(s.x[:, 1], x0[:, 0] ** 2, atol=1e-6)
    # Ill-posed evaluations are never accepted.
    def bad(x):
        f, g, ok = rosen(x)
        return f, g, ok & (x[:, 0] < -1.1)
    s = _run(bad, x0[:1], 20, max_step=0.5)
    assert float(s.x[0, 0]) < -1.1 or torch.equal(s.x, x0[:1])
