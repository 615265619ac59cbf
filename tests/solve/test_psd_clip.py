"""The PSD projection's derivative (:class:`madg.solve.regularize.PSDClip`): the derivative
of the matrix function max(A, 0) by divided differences, against central finite
differences and against autograd through ``eigh`` where that is finite; finite where
eigenvalues repeat (autograd through ``eigh`` is NaN there: the negative control)."""

from __future__ import annotations

import math

import pytest
import torch

from madg.solve.regularize import PSDClip

F64 = torch.float64


def _sym(a: torch.Tensor) -> torch.Tensor:
    return 0.5 * (a + a.transpose(-1, -2))


def _by_eigh(a: torch.Tensor) -> torch.Tensor:
    w, V = torch.linalg.eigh(a)
    return (V * w.clamp(min=0.0).unsqueeze(-2)) @ V.transpose(-1, -2)


def _rotated(eigenvalues: list[float], gen: torch.Generator) -> torch.Tensor:
    Q, _ = torch.linalg.qr(torch.randn(len(eigenvalues), len(eigenvalues), generator=gen,
                                       dtype=F64))
    return Q @ torch.diag(torch.tensor(eigenvalues, dtype=F64)) @ Q.T


def _central(a: torch.Tensor, weight: torch.Tensor, direction: torch.Tensor,
             h: float = 1e-6) -> float:
    def loss(m: torch.Tensor) -> float:
        return float((weight * _by_eigh(m)).sum())

    return (loss(a + h * direction) - loss(a - h * direction)) / (2 * h)


def _directional(a: torch.Tensor, weight: torch.Tensor, direction: torch.Tensor) -> float:
    x = a.clone().requires_grad_(True)
    (weight * PSDClip.apply(x)).sum().backward()
    assert x.grad is not None
    return float((x.grad * direction).sum())


def test_forward_equals_the_eigenvalue_clip() -> None:
    gen = torch.Generator().manual_seed(0)
    a = _sym(torch.randn(7, 5, 5, generator=gen, dtype=F64))
    assert torch.equal(PSDClip.apply(a), _by_eigh(a))


def test_gradient_matches_eigh_autograd_and_finite_differences() -> None:
    # Distinct eigenvalues of both signs: every derivative is defined.
    gen = torch.Generator().manual_seed(1)
    a = _sym(torch.randn(4, 6, 6, generator=gen, dtype=F64))
    weight = torch.randn(4, 6, 6, generator=gen, dtype=F64)
    x1, x2 = a.clone().requires_grad_(True), a.clone().requires_grad_(True)
    (weight * PSDClip.apply(x1)).sum().backward()
    (weight * _by_eigh(x2)).sum().backward()
    assert x1.grad is not None and x2.grad is not None
    # eigh's autograd treats the input as symmetric too: compare the symmetric parts.
    torch.testing.assert_close(_sym(x1.grad), _sym(x2.grad), rtol=1e-9, atol=1e-10)
    for _ in range(3):
        d = _sym(torch.randn(4, 6, 6, generator=gen, dtype=F64))
        fd = _central(a, weight, d)
        assert abs(_directional(a, weight, d) - fd) <= 1e-6 * (1 + abs(fd))


def test_gradient_is_finite_and_right_where_eigenvalues_repeat() -> None:
    gen = torch.Generator().manual_seed(2)
    # A repeated positive eigenvalue and a negative one: max(A, 0) is smooth here.
    a = _rotated([2.0, 2.0, -1.0, 0.5, -3.0], gen)
    weight = torch.randn(5, 5, generator=gen, dtype=F64)
    for _ in range(3):
        d = _sym(torch.randn(5, 5, generator=gen, dtype=F64))
        fd = _central(a, weight, d)
        assert abs(_directional(a, weight, d) - fd) <= 1e-6 * (1 + abs(fd))
    # A cost that ignores some coordinates: an indefinite 2x2 block padded with zero
    # rows (eigenvalue 0 three times), as a pairwise cost's Hessian over the others'
    # velocities. Perturbations of the block are differentiable directions.
    b = torch.zeros(5, 5, dtype=F64)
    b[:2, :2] = torch.tensor([[1.0, 2.0], [2.0, -1.0]], dtype=F64)
    x = b.clone().requires_grad_(True)
    (weight * PSDClip.apply(x)).sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())
    d = torch.zeros(5, 5, dtype=F64)
    d[:2, :2] = _sym(torch.randn(2, 2, generator=gen, dtype=F64))
    fd = _central(b, weight, d)
    assert abs(float((x.grad * d).sum()) - fd) <= 1e-6 * (1 + abs(fd))
    # The negative control: autograd through eigh is not finite there.
    y = b.clone().requires_grad_(True)
    (weight * _by_eigh(y)).sum().backward()
    assert y.grad is not None and not bool(torch.isfinite(y.grad).all())


class _Bump(torch.nn.Module):
    """Agent i's cost: goal distance, a Gaussian bump on the distance to the other agent
    (indefinite near it: the solver projects the state Hessian) and control effort; no
    velocity enters, so the projected Hessian has repeated zero eigenvalues."""

    def __init__(self, i: int) -> None:
        super().__init__()
        self.i = i
        self.w = torch.nn.Parameter(torch.tensor(4.0, dtype=F64))

    def forward(self, x: torch.Tensor, u: torch.Tensor | None, t: torch.Tensor,
                params: dict[str, torch.Tensor]) -> torch.Tensor:
        i, j = self.i, 1 - self.i
        p, q = x[..., 4 * i : 4 * i + 2], x[..., 4 * j : 4 * j + 2]
        c = ((p - params["goal"]) ** 2).sum(-1)
        c = c + self.w * torch.exp(-((p - q) ** 2).sum(-1) / 0.5)
        return c if u is None else c + 0.1 * (u[..., 2 * i : 2 * i + 2] ** 2).sum(-1)


def test_equilibrium_gradient_through_a_clipped_degenerate_hessian(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Two double integrators that pass close: the bump's state Hessian is indefinite
    # and the solver clips it. The implicit gradient in the bump's weight matches
    # central differences of the converged solver; with autograd through eigh (the
    # negative control) it is NaN.
    import madg.solve.differentiable as differentiable
    from madg.game.dynamics import DoubleIntegrator
    from madg.game.game import Agent, Game
    from madg.solve import SolverSettings, solve_game
    from madg.solve.implicit import AdjointSettings, solve_game_differentiable

    costs = [_Bump(0), _Bump(1)]
    goals = (torch.tensor([[2.0, 0.3]], dtype=F64), torch.tensor([[-2.0, -0.3]], dtype=F64))
    game = Game(agents=tuple(Agent(dynamics=DoubleIntegrator(0.1), cost=c, name=f"a{k}")
                             for k, c in enumerate(costs)),
                horizon=20, dt=0.1, params=tuple({"goal": g} for g in goals))
    x0 = torch.tensor([[-1.0, 0.0, 0.0, 0.0, 1.0, 0.05, 0.0, 0.0]], dtype=F64)
    settings = SolverSettings(max_iterations=100, tolerance=1e-10)

    def gradient() -> float:
        costs[0].w.grad = None
        sol = solve_game_differentiable(game, x0, settings,
                                        adjoint=AdjointSettings(policies=False))
        assert bool(sol.converged.all())
        sol.states.sum().backward()
        assert costs[0].w.grad is not None
        return float(costs[0].w.grad)

    h = 1e-5
    with torch.no_grad():
        costs[0].w += h
        plus = float(solve_game(game, x0, settings).states.sum())
        costs[0].w -= 2 * h
        minus = float(solve_game(game, x0, settings).states.sum())
        costs[0].w += h
    fd = (plus - minus) / (2 * h)
    g = gradient()
    assert abs(g - fd) <= 1e-5 * (1 + abs(fd)), (g, fd)

    class _ByEigh:
        apply = staticmethod(_by_eigh)

    monkeypatch.setattr(differentiable, "PSDClip", _ByEigh)
    assert math.isnan(gradient())
