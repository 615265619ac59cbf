"""Autodiff expansions against finite differences: every built-in cost feature (inside a
FeatureCost), QuadraticCost and a generic (unstructured) cost, the generic
batched_gradient_hessian, and the linearization of DoubleIntegrator and Unicycle.
Convexified Hessians are PSD with unchanged gradients."""

from __future__ import annotations

import math

import pytest
import torch

from madg.game import (
    AccelerationNorm,
    Agent,
    Collision,
    ControlEffort,
    DoubleIntegrator,
    FeatureCost,
    Game,
    GoalDistance,
    GoalQuadratic,
    InverseDistance,
    QuadraticCost,
    ReferenceTracking,
    Speed,
    Unicycle,
)
from madg.solve.derivatives import batched_gradient_hessian
from madg.solve.expand import linearize_dynamics, quadratize_costs

F64 = torch.float64
B, T, N, DT = 2, 2, 3, 0.1
n_i, m_i = 4, 2
n, M = N * n_i, N * m_i


# ---- finite differences -----------------------------------------------------------------


def fd_gradient_hessian(f, z, h1=1e-5, h2=1e-4):
    """Central differences of f: (K, d) -> (K,) at each row of z (S, d), from values only."""
    S, d = z.shape
    E = torch.eye(d, dtype=F64)

    def ev(pts):  # pts (S, k..., d)
        lead = pts.shape[1:-1]
        return f(pts.reshape(S, -1, d)).reshape(S, *lead)

    g = (ev(z[:, None] + h1 * E) - ev(z[:, None] - h1 * E)) / (2 * h1)
    Ej, Ek = (h2 * E)[:, None], (h2 * E)[None, :]
    zz = z[:, None, None]
    H = (ev(zz + Ej + Ek) - ev(zz + Ej - Ek) - ev(zz - Ej + Ek) + ev(zz - Ej - Ek)) / (4 * h2 * h2)
    return g, 0.5 * (H + H.transpose(-1, -2))


def random_point(gen):
    """States (B, T+1, n) with agents' positions well apart, nonzero controls (B, T, M)."""
    x = torch.randn(B, T + 1, n, generator=gen, dtype=F64)
    centers = torch.tensor([[0.0, 0.0], [1.5, 0.3], [0.2, 1.4]], dtype=F64)
    for i in range(N):
        x[..., n_i * i : n_i * i + 2] = centers[i] + 0.2 * x[..., n_i * i : n_i * i + 2]
    u = 0.5 + torch.rand(B, T, M, generator=gen, dtype=F64)
    u = u * torch.where(torch.rand(B, T, M, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    return x, u


def pos(i):
    return (n_i * i, n_i * i + 1)


def others(i):
    return tuple(pos(j) for j in range(N) if j != i)


def ctrl(i):
    return (m_i * i, m_i * i + 1)


FEATURES = {
    "goal_distance": lambda i: GoalDistance(position=pos(i)),
    "goal_quadratic": lambda i: GoalQuadratic(position=pos(i)),
    "inverse_distance": lambda i: InverseDistance(position=pos(i), others=others(i)),
    "collision": lambda i: Collision(position=pos(i), others=others(i)),
    "acceleration_norm": lambda i: AccelerationNorm(control=ctrl(i)),
    "control_effort": lambda i: ControlEffort(control=ctrl(i)),
    "reference_tracking": lambda i: ReferenceTracking(state=tuple(range(n_i * i, n_i * i + 4))),
    "speed": lambda i: Speed(velocity=(n_i * i + 2, n_i * i + 3)),
}
NONCONVEX = {"inverse_distance", "collision"}


class Unstructured:
    """A feature without ``inputs``/``pair``: the cost takes the generic autodiff path."""

    name = "unstructured"

    def __init__(self, i):
        self.i = i

    def __call__(self, x, u, t, params):
        p = x[..., n_i * self.i : n_i * self.i + 2]
        c = torch.sin(p[..., 0]) * torch.cos(x[..., -1]) + 0.1 * t * (p**2).sum(-1)
        if u is not None:
            c = c + u[..., m_i * self.i] * x[..., 0] + torch.tanh(u).sum(-1)
        return c


def make_game(features, weights, terminal=True, dynamics=DoubleIntegrator):
    gen = torch.Generator().manual_seed(11)
    agents, params = [], []
    for i in range(N):
        agents.append(
            Agent(dynamics(DT), FeatureCost(tuple(f(i) for f in features), terminal=terminal))
        )
        params.append(
            {
                "weights": weights[:, i],
                # Goals >= 1 m away: the smoothed distance is then far from its kink.
                "goal": 3.0 + torch.randn(B, 2, generator=gen, dtype=F64),
                "radius": torch.full((B,), 0.25, dtype=F64),
                "reference": torch.randn(B, T + 1, n_i, generator=gen, dtype=F64),
            }
        )
    return Game(agents=tuple(agents), horizon=T, dt=DT, params=tuple(params),
                time_varying=frozenset({"reference"}))


def fd_expansion(game, x, u):
    """Each agent's stage and terminal gradients/Hessians by finite differences of its cost
    evaluated sample by sample with its parameters at that step."""
    C = torch.zeros(B, T, N, n + M, n + M, dtype=F64)
    c = torch.zeros(B, T, N, n + M, dtype=F64)
    Q_T = torch.zeros(B, N, n, n, dtype=F64)
    l_T = torch.zeros(B, N, n, dtype=F64)
    for i, agent in enumerate(game.agents):
        for b in range(B):
            for t in range(T + 1):
                p = {k: v[b : b + 1, t] if k in game.time_varying else v[b : b + 1]
                     for k, v in game.params[i].items()}

                def f(pts, t=t, p=p, agent=agent):
                    K = pts.shape[1]
                    pk = {k: v.expand(K, *v.shape[1:]) for k, v in p.items()}
                    tt = torch.full((K,), float(t), dtype=F64)
                    w = pts[0]
                    if t == T:
                        return agent.cost(w, None, tt, pk).unsqueeze(0)
                    return agent.cost(w[:, :n], w[:, n:], tt, pk).unsqueeze(0)

                if t == T:
                    g, H = fd_gradient_hessian(f, x[b, T].unsqueeze(0))
                    l_T[b, i], Q_T[b, i] = g[0], H[0]
                else:
                    z = torch.cat([x[b, t], u[b, t]]).unsqueeze(0)
                    g, H = fd_gradient_hessian(f, z)
                    c[b, t, i], C[b, t, i] = g[0], H[0]
    return C, c, Q_T, l_T


def _check_against_fd(game, x, u):
    C, c, Q_T, l_T = quadratize_costs(game, x, u, convexify=False)
    C_fd, c_fd, Q_fd, l_fd = fd_expansion(game, x, u)
    torch.testing.assert_close(c, c_fd, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(l_T, l_fd, rtol=1e-6, atol=1e-7)
    scale = 1.0 + C_fd.abs().max()
    torch.testing.assert_close(C / scale, C_fd / scale, rtol=0, atol=1e-6)
    torch.testing.assert_close(Q_T / scale, Q_fd / scale, rtol=0, atol=1e-6)
    return C, c, Q_T, l_T


def _weights(k, gen, sign=1.0):
    return sign * (0.5 + torch.rand(B, N, k, generator=gen, dtype=F64))


@pytest.mark.parametrize("name", sorted(FEATURES))
def test_feature_expansion_matches_finite_differences(name):
    gen = torch.Generator().manual_seed(1)
    game = make_game([FEATURES[name]], _weights(1, gen))
    x, u = random_point(gen)
    C, _, Q_T, _ = _check_against_fd(game, x, u)
    assert C.abs().max() > 1e-3  # the feature is not trivially zero here


def test_all_features_together_and_non_terminal_cost():
    gen = torch.Generator().manual_seed(2)
    feats = [FEATURES[k] for k in sorted(FEATURES)]
    _check_against_fd(make_game(feats, _weights(len(feats), gen)), *random_point(gen))
    game = make_game(feats, _weights(len(feats), gen), terminal=False)
    x, u = random_point(gen)
    _, _, Q_T, l_T = _check_against_fd(game, x, u)
    assert bool((Q_T == 0).all()) and bool((l_T == 0).all())


def test_unstructured_and_quadratic_costs_match_finite_differences():
    gen = torch.Generator().manual_seed(3)
    game = make_game([lambda i: Unstructured(i)], _weights(1, gen))
    _check_against_fd(game, *random_point(gen))

    X = torch.randn(n, n, generator=gen, dtype=F64)
    Y = torch.randn(M, M, generator=gen, dtype=F64)
    cost = QuadraticCost(
        Q=X + X.T, R=Y @ Y.T, q=torch.randn(n, generator=gen, dtype=F64),
        H=torch.randn(M, n, generator=gen, dtype=F64), r=torch.randn(M, generator=gen, dtype=F64),
        Q_T=X @ X.T, q_T=torch.randn(n, generator=gen, dtype=F64),
    )
    qgame = Game(agents=tuple(Agent(DoubleIntegrator(DT), cost) for _ in range(N)), horizon=T,
                 dt=DT)
    x, u = random_point(gen)
    C, c, Q_T, l_T = quadratize_costs(qgame, x, u, convexify=False)
    # Closed form: Hessian [[Q, H'], [H, R]], gradient (Q x + q + H'u, R u + H x + r).
    top = torch.cat([cost.Q, cost.H.T], 1)
    Hz = torch.cat([top, torch.cat([cost.H, cost.R], 1)], 0)
    torch.testing.assert_close(C, Hz.expand_as(C), rtol=1e-12, atol=1e-12)
    gx = x[:, :T] @ cost.Q.T + cost.q + u @ cost.H
    gu = u @ cost.R.T + x[:, :T] @ cost.H.T + cost.r
    torch.testing.assert_close(c[:, :, 0], torch.cat([gx, gu], -1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(Q_T[:, 0], cost.Q_T.expand(B, n, n), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(l_T[:, 0], x[:, T] @ cost.Q_T.T + cost.q_T, rtol=1e-12, atol=1e-12)


def test_batched_gradient_hessian_matches_finite_differences():
    gen = torch.Generator().manual_seed(4)
    W = torch.randn(5, 5, generator=gen, dtype=F64)

    def f(z):
        quad = ((z @ W) * z).sum(-1)
        return torch.sin(z[:, 0] * z[:, 1]) + quad + torch.exp(0.3 * z[:, 4]) * z[:, 2]

    z = torch.randn(6, 5, generator=gen, dtype=F64)
    g, H = batched_gradient_hessian(f, z)

    def fk(pts):
        return f(pts.reshape(-1, 5)).reshape(pts.shape[:-1])

    g_fd, H_fd = fd_gradient_hessian(fk, z)
    torch.testing.assert_close(g, g_fd, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(H, H_fd, rtol=1e-5, atol=1e-6)
    assert torch.allclose(H, H.transpose(-1, -2))


# ---- convexification --------------------------------------------------------------------


def _min_eig(S):
    return torch.linalg.eigvalsh(0.5 * (S + S.transpose(-1, -2))).min()


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_convexified_feature_hessians_are_psd_with_exact_gradients(sign):
    gen = torch.Generator().manual_seed(5)
    feats = [FEATURES[k] for k in sorted(FEATURES)]
    # sign -1: negative weights make even the convex features concave.
    game = make_game(feats, _weights(len(feats), gen, sign))
    x, u = random_point(gen)
    C0, c0, QT0, lT0 = quadratize_costs(game, x, u, convexify=False)
    C1, c1, QT1, lT1 = quadratize_costs(game, x, u, convexify=True)
    torch.testing.assert_close(c1, c0, rtol=0, atol=0)
    torch.testing.assert_close(lT1, lT0, rtol=0, atol=0)
    scale = float(C0.abs().max())
    assert _min_eig(C1) > -1e-9 * scale
    assert _min_eig(QT1) > -1e-9 * scale
    # Negative control: without convexification the Hessians are indefinite here.
    assert _min_eig(C0) < -1e-3


@pytest.mark.parametrize("name", sorted(set(FEATURES) - NONCONVEX))
def test_convexify_keeps_convex_features_exact(name):
    gen = torch.Generator().manual_seed(6)
    game = make_game([FEATURES[name]], _weights(1, gen))
    x, u = random_point(gen)
    C0, *_ = quadratize_costs(game, x, u, convexify=False)
    C1, *_ = quadratize_costs(game, x, u, convexify=True)
    torch.testing.assert_close(C1, C0, rtol=1e-12, atol=1e-12)


def test_convexified_unstructured_cost_blocks_are_psd():
    gen = torch.Generator().manual_seed(7)
    game = make_game([lambda i: Unstructured(i)], _weights(1, gen))
    x, u = random_point(gen)
    C0, c0, QT0, _ = quadratize_costs(game, x, u, convexify=False)
    C1, c1, QT1, _ = quadratize_costs(game, x, u, convexify=True)
    torch.testing.assert_close(c1, c0, rtol=0, atol=0)
    assert _min_eig(C0[..., :n, :n]) < -1e-3  # negative control
    assert _min_eig(C1[..., :n, :n]) > -1e-9
    assert _min_eig(QT1) > -1e-9
    for i, us in enumerate(game.control_slices):
        own = slice(n + us.start, n + us.stop)
        assert _min_eig(C1[:, :, i, own, own]) > -1e-9


# ---- dynamics -----------------------------------------------------------------------------


def fd_jacobian(f, z, h=1e-6):
    d = z.shape[-1]
    E = torch.eye(d, dtype=F64)
    cols = [(f(z + h * E[j]) - f(z - h * E[j])) / (2 * h) for j in range(d)]
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("mix", ["double_integrator", "unicycle", "mixed"])
def test_linearize_dynamics_matches_finite_differences(mix):
    gen = torch.Generator().manual_seed(8)
    kinds = {"double_integrator": [DoubleIntegrator] * N, "unicycle": [Unicycle] * N,
             "mixed": [DoubleIntegrator, Unicycle, DoubleIntegrator]}[mix]
    game = Game(
        agents=tuple(Agent(k(DT), ControlEffortCost()) for k in kinds), horizon=T, dt=DT
    )
    x = torch.randn(B, T, n, generator=gen, dtype=F64)
    u = torch.randn(B, T, M, generator=gen, dtype=F64)
    A, Bm = linearize_dynamics(game, x, u)
    assert A.shape == (B, T, n, n) and Bm.shape == (B, T, n, M)

    def step(w):
        return game.step(w[..., :n], w[..., n:])

    J = fd_jacobian(step, torch.cat([x, u], -1))
    torch.testing.assert_close(A, J[..., :n], rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(Bm, J[..., n:], rtol=1e-7, atol=1e-8)

    # Hand values of each agent's block.
    for i, k in enumerate(kinds):
        xs, us = game.state_slices[i], game.control_slices[i]
        Ai, Bi = A[..., xs, xs], Bm[..., xs, us]
        xi = x[..., xs]
        eA = torch.eye(4, dtype=F64).expand_as(Ai).clone()
        eB = torch.zeros_like(Bi)
        eB[..., 2, 0] = eB[..., 3, 1] = DT
        if k is DoubleIntegrator:
            eA[..., 0, 2] = eA[..., 1, 3] = DT
        else:
            v, th = xi[..., 2], xi[..., 3]
            eA[..., 0, 2], eA[..., 0, 3] = torch.cos(th) * DT, -v * torch.sin(th) * DT
            eA[..., 1, 2], eA[..., 1, 3] = torch.sin(th) * DT, v * torch.cos(th) * DT
        torch.testing.assert_close(Ai, eA, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(Bi, eB, rtol=1e-12, atol=1e-12)
    # Agents' dynamics are independent: the off-diagonal blocks are zero.
    mask = torch.block_diag(*[torch.ones(4, 4)] * N).bool()
    assert bool((A[..., ~mask] == 0).all())


class ControlEffortCost:
    def __call__(self, x, u, t, params):
        return x.new_zeros(x.shape[:-1]) if u is None else (u * u).sum(-1)


def test_fd_helper_detects_a_wrong_hessian():
    """Negative control for the finite-difference reference: a feature with a deliberately
    wrong analytic second derivative would be caught by the same tolerance."""
    z = torch.tensor([[0.3, -0.7]], dtype=F64)

    def f(pts):
        return torch.sin(pts[..., 0]) * pts[..., 1] ** 2

    g_fd, H_fd = fd_gradient_hessian(f, z)
    H_true = torch.tensor([[-math.sin(0.3) * 0.49, 2 * math.cos(0.3) * -0.7],
                           [2 * math.cos(0.3) * -0.7, 2 * math.sin(0.3)]], dtype=F64)
    torch.testing.assert_close(H_fd[0], H_true, rtol=0, atol=1e-6)
    assert (H_fd[0] - 1.01 * H_true).abs().max() > 1e-6
