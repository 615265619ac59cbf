"""The compiled backward pass (numba) against the torch pass it replaces on the CPU.

Both solve the same recursion; they differ only in the order of floating-point
operations (and the kernel's elimination pivots only where a pivot is small), so every
output must agree to rounding on random general games: dense A and B, cross and linear
terms, indefinite couplings, any batch size (the kernel works in blocks of games)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from madg.solve import kernels, solve_game, solve_lq_game
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.kernels import LANES, kernel_available
from madg.solve.lq import LQGame

pytestmark = pytest.mark.skipif(not kernel_available(), reason="numba kernel unavailable")


def random_game(gen: torch.Generator, b: int, T: int, n: int, dims: tuple[int, ...]) -> LQGame:
    N, M = len(dims), sum(dims)
    kw = dict(dtype=torch.float64)
    A = torch.eye(n, **kw) + torch.randn(b, T, n, n, generator=gen, **kw) / n
    B = torch.randn(b, T, n, M, generator=gen, **kw) / n**0.5
    X = torch.randn(b, T, N, n, n, generator=gen, **kw)
    Q = X @ X.mT / n
    Y = 0.1 * torch.randn(b, T, N, M, M, generator=gen, **kw)
    R = Y + Y.mT
    starts = np.cumsum([0, *dims])
    for i in range(N):
        s = slice(starts[i], starts[i + 1])
        W = torch.randn(b, T, dims[i], dims[i], generator=gen, **kw)
        R[:, :, i, s, s] = W @ W.mT / dims[i] + torch.eye(dims[i], **kw)
    H = 0.2 * torch.randn(b, T, N, M, n, generator=gen, **kw)
    XT = torch.randn(b, N, n, n, generator=gen, **kw)
    return LQGame(
        A=A,
        B=B,
        Q=Q,
        l=torch.randn(b, T, N, n, generator=gen, **kw),
        R=R,
        H=H,
        r=torch.randn(b, T, N, M, generator=gen, **kw),
        Q_T=XT @ XT.mT / n + 0.1 * torch.eye(n, **kw),
        l_T=torch.randn(b, N, n, generator=gen, **kw),
        control_dims=dims,
    )


def both(game: LQGame, monkeypatch: pytest.MonkeyPatch, **kw: object):
    fast = solve_lq_game(game, check=False, **kw)
    with monkeypatch.context() as m:
        m.setenv("MADG_NO_KERNEL", "1")
        ref = solve_lq_game(game, check=False, **kw)
    return fast, ref


def assert_close(fast, ref, rtol: float = 1e-9) -> None:
    for k in ("P", "a", "Z", "zeta", "control_gradient", "own_hessian", "covariance"):
        f, r = getattr(fast, k), getattr(ref, k)
        if r is None:
            assert f is None
            continue
        scale = r.abs().max().clamp(min=1.0)
        assert torch.allclose(f, r, rtol=0, atol=rtol * float(scale)), k
    assert torch.equal(fast.ok, ref.ok)


@pytest.mark.parametrize(
    ("b", "n", "dims"),
    [(1, 3, (1,)), (3, 4, (1, 2)), (LANES + 5, 5, (2, 1, 1)), (2 * LANES + 3, 6, (2, 2)),
     # 13 controls: the value update's groups of 8, 4 and 1 controls; 9 dense states:
     # the dynamics' columns in pairs and a single entry.
     (5, 9, (3, 4, 3, 3))],
)
@pytest.mark.parametrize("keep_values", [True, False])
def test_kernel_matches_torch_on_random_games(
    b: int, n: int, dims: tuple[int, ...], keep_values: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    gen = torch.Generator().manual_seed(b * 100 + n)
    game = random_game(gen, b, 7, n, dims)
    fast, ref = both(game, monkeypatch, keep_values=keep_values)
    assert bool(ref.ok.all())
    assert_close(fast, ref)


def test_kernel_pivots_where_a_leading_pivot_vanishes(monkeypatch: pytest.MonkeyPatch) -> None:
    """A coupled system whose first pivot is exactly zero but which is regular: the
    kernel's elimination without pivoting would divide by zero; it must redo that game
    with partial pivoting and agree with torch (LU with pivoting)."""
    gen = torch.Generator().manual_seed(3)
    game = random_game(gen, 4, 1, 2, (1, 1))
    # One step, zero terminal value: S = [R^1 row 1; R^2 row 2]. Game 2 gets S = [[0, 1],
    # [1, 0]] (regular, zero first pivot); its own-control Hessians are then not positive
    # definite, so ok is False there in both passes, but the strategies still agree.
    R = game.R.clone()
    R[2, 0, 0] = torch.tensor([[0.0, 1.0], [1.0, 5.0]], dtype=torch.float64)
    R[2, 0, 1] = torch.tensor([[5.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    Z = torch.zeros_like(game.Q_T)
    g2 = replace(game, R=R, Q_T=Z, l_T=torch.zeros_like(game.l_T))
    fast, ref = both(g2, monkeypatch)
    assert torch.isfinite(fast.P).all()
    assert_close(fast, ref)
    assert not bool(fast.ok[2]) and bool(fast.ok[[0, 1, 3]].all())


def test_kernel_flags_a_singular_coupled_system(monkeypatch: pytest.MonkeyPatch) -> None:
    gen = torch.Generator().manual_seed(4)
    game = random_game(gen, 3, 2, 2, (1, 1))
    R = game.R.clone()
    R[1, 1, 0] = torch.tensor([[1.0, 1.0], [1.0, 5.0]], dtype=torch.float64)
    R[1, 1, 1] = torch.tensor([[5.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    H = torch.zeros_like(game.H)
    B = torch.zeros_like(game.B)  # S is R's own rows: [[1, 1], [1, 1]], singular
    g2 = replace(game, B=B, R=R, H=H)
    fast, ref = both(g2, monkeypatch)
    assert fast.ok.tolist() == ref.ok.tolist() == [True, False, True]
    good = torch.tensor([0, 2])
    for k in ("P", "a"):
        assert torch.allclose(getattr(fast, k)[good], getattr(ref, k)[good], atol=1e-10)


def test_torch_pass_serves_gradients_and_other_dtypes() -> None:
    """Inputs that need gradients (or float32) take the torch pass, so autograd works."""
    gen = torch.Generator().manual_seed(5)
    game = random_game(gen, 2, 3, 3, (1, 1))
    Q = game.Q.clone().requires_grad_(True)
    g2 = replace(game, Q=Q)
    assert not kernels.serves_game(g2)
    sol = solve_lq_game(g2)
    sol.P.sum().backward()
    assert Q.grad is not None and torch.isfinite(Q.grad).all()
    g32 = LQGame(**{k: getattr(game, k).float() for k in ("A", "B", "Q", "l", "R", "H", "r",
                                                           "Q_T", "l_T")}, control_dims=(1, 1))
    assert not kernels.serves_game(g32)
    assert kernels.serves_game(game)


def test_solve_game_is_the_same_with_either_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    game, x0 = crossing_benchmark_game(agents=2, batch=6, horizon=20)
    fast = solve_game(game, x0)
    monkeypatch.setenv("MADG_NO_KERNEL", "1")
    ref = solve_game(game, x0)
    assert torch.equal(fast.iterations, ref.iterations)
    assert torch.allclose(fast.states, ref.states, atol=1e-8)
    assert torch.allclose(fast.gains, ref.gains, atol=1e-7)


@pytest.mark.parametrize("model", ["unicycle", "double_integrator", "mixed"])
def test_compiled_rollout_matches_torch(model: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled closed-loop rollout of the built-in models equals the torch one, and
    a model it does not know (linear dynamics) takes the torch path."""
    from madg.game.dynamics import DoubleIntegrator, LinearDynamics, Unicycle
    from madg.solve import ilq

    gen = torch.Generator().manual_seed(6)
    b, T, N = 5, 9, 3
    dyn = {
        "unicycle": [Unicycle(dt=0.1)] * N,
        "double_integrator": [DoubleIntegrator(dt=0.2)] * N,
        "mixed": [Unicycle(dt=0.1), DoubleIntegrator(dt=0.05), Unicycle(dt=0.3)],
    }[model]

    class _Agent:
        def __init__(self, d: object) -> None:
            self.dynamics = d

    class _G:
        agents = [_Agent(d) for d in dyn]
        state_slices = [slice(4 * i, 4 * i + 4) for i in range(N)]
        control_slices = [slice(2 * i, 2 * i + 2) for i in range(N)]

        def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return torch.cat([d(x[:, s], u[:, c]) for d, s, c in
                              zip(dyn, self.state_slices, self.control_slices, strict=True)], -1)

    g = _G()
    x0 = torch.randn(b, 4 * N, generator=gen, dtype=torch.float64)
    xbar = torch.randn(b, T + 1, 4 * N, generator=gen, dtype=torch.float64)
    ubar = torch.randn(b, T, 2 * N, generator=gen, dtype=torch.float64)
    P = 0.1 * torch.randn(b, T, 2 * N, 4 * N, generator=gen, dtype=torch.float64)
    a = torch.randn(b, T, 2 * N, generator=gen, dtype=torch.float64)
    alpha = torch.rand(b, generator=gen, dtype=torch.float64)
    index = torch.tensor([3, 0, 3, 1])  # games may repeat (several step sizes)
    steps = torch.tensor([1.0, 0.5, 0.25, 0.125], dtype=torch.float64)
    xs, us = ilq.rollout(g, x0, xbar, ubar, P, a, alpha)  # type: ignore[arg-type]
    xi, ui = ilq.rollout(g, x0, xbar, ubar, P, a, steps, index)  # type: ignore[arg-type]
    monkeypatch.setenv("MADG_NO_KERNEL", "1")
    xr, ur = ilq.rollout(g, x0, xbar, ubar, P, a, alpha)  # type: ignore[arg-type]
    xri, uri = ilq.rollout(g, x0, xbar, ubar, P, a, steps, index)  # type: ignore[arg-type]
    for fast, ref in ((xs, xr), (us, ur), (xi, xri), (ui, uri)):
        assert torch.allclose(fast, ref, rtol=1e-12, atol=1e-12)
    assert xi.shape == (4, T + 1, 4 * N)
    monkeypatch.delenv("MADG_NO_KERNEL")
    g.agents[0] = _Agent(LinearDynamics(torch.eye(4), torch.zeros(4, 2)))
    assert kernels.rollout(g, x0, xbar, ubar, P, a, alpha, None) is None  # type: ignore[arg-type]


@pytest.mark.parametrize("convexify", [True, False])
@pytest.mark.parametrize("terminal", [True, False])
def test_compiled_expansion_matches_torch(
    convexify: bool, terminal: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every built-in feature at once, three agents (pairs over two others), close
    enough that the pairwise Hessians are indefinite (convexify projects them): the
    compiled expansion writes what the torch expansion writes, and the same pattern."""
    from tests.solve.test_approximate import FEATURES, _weights, make_game, random_point

    from madg.solve.expand import quadratize_stage

    gen = torch.Generator().manual_seed(8)
    feats = [FEATURES[k] for k in sorted(FEATURES)]
    game = make_game(feats, _weights(len(feats), gen), terminal=terminal)
    x, u = random_point(gen)
    x[..., 4:6] = x[..., 0:2] + 0.3  # agents 0 and 1 close: collision cost active
    C1, QT1, lT1, pat1 = quadratize_stage(game, x, u, convexify)
    monkeypatch.setenv("MADG_NO_KERNEL", "1")
    C0, QT0, lT0, pat0 = quadratize_stage(game, x, u, convexify)
    for fast, ref in ((C1, C0), (QT1, QT0), (lT1, lT0)):
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    assert (pat1 == pat0).all()
    assert float(C0.abs().max()) > 0
    assert (float(QT0.abs().max()) > 0) == terminal


@pytest.mark.parametrize("terminal", [True, False])
def test_compiled_total_costs_match_torch(terminal: bool) -> None:
    """Every built-in feature at once, three agents, two of them close (the collision
    cost live, one pair nearly coincident): the compiled total costs of a trajectory equal
    :func:`madg.solve.total_costs` (torch) to rounding, terminal costs or none."""
    from tests.solve.test_approximate import FEATURES, _weights, make_game, random_point

    from madg.solve import total_costs
    from madg.solve.kernels.features import compiled_total_costs, describe_costs

    gen = torch.Generator().manual_seed(9)
    feats = [FEATURES[k] for k in sorted(FEATURES)]
    game = make_game(feats, _weights(len(feats), gen), terminal=terminal)
    x, u = random_point(gen)
    x[..., 4:6] = x[..., 0:2] + 0.3
    x[0, 1, 4:6] = x[0, 1, 0:2] + 1e-3  # nearly coincident agents
    described = describe_costs(game, x)
    assert described is not None
    out = x.new_empty(x.shape[0], game.num_agents)
    compiled_total_costs(x.numpy(), u.numpy(), described[0], out.numpy(), threads=1)
    ref = total_costs(game, x, u)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    assert float(ref.abs().min()) > 0


def test_compiled_linearization_matches_torch() -> None:
    """A and B of mixed built-in models from the compiled kernel equal the torch
    linearization, the structural pattern covers every nonzero entry, and a non-finite
    state flags its game."""
    from tests.solve.test_approximate import FEATURES, _weights, make_game, random_point

    from madg.solve.expand import linearize_dynamics

    gen = torch.Generator().manual_seed(9)
    for dyn in ("unicycle", "double_integrator"):
        from madg.game import DoubleIntegrator, Unicycle

        game = make_game([FEATURES["goal_distance"]], _weights(1, gen),
                         dynamics=Unicycle if dyn == "unicycle" else DoubleIntegrator)
        x, u = random_point(gen)
        x[1, 1, 3] = float("nan")
        out = kernels.linearize(game, x)
        assert out is not None
        A, Bm, finite, (a_pat, b_pat) = out
        A0, B0 = linearize_dynamics(game, x[:, :-1], u)
        ok = torch.tensor([0])
        torch.testing.assert_close(A[ok], A0[ok], rtol=1e-14, atol=1e-14)
        torch.testing.assert_close(Bm, B0, rtol=1e-14, atol=1e-14)
        assert not (A0[ok].ne(0).flatten(0, 1).any(0).numpy() & ~a_pat).any()
        assert not (B0.ne(0).flatten(0, 1).any(0).numpy() & ~b_pat).any()
        assert finite.tolist() == ([True, False] if dyn == "unicycle" else [True, True])


def test_solves_from_two_threads_agree_with_one() -> None:
    """numba's thread pool is entered by one Python thread at a time (a lock), so
    concurrent solves neither crash nor differ from a solve alone."""
    from concurrent.futures import ThreadPoolExecutor

    game, x0 = crossing_benchmark_game(agents=2, batch=3, horizon=15)
    alone = solve_game(game, x0)
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda _: solve_game(game, x0), range(4)))
    for r in results:
        assert torch.equal(r.states, alone.states)
        assert torch.equal(r.iterations, alone.iterations)
