"""A one-agent LQ game is discrete-time LQR: compare with an independent numpy Riccati
recursion and, over a long horizon, with scipy's stationary DARE gain."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from madg.solve import solve_lq_game
from madg.solve.lq import LQGame


def riccati_lqr(A, B, Q, R, Q_T, l, l_T, T):
    """Finite-horizon LQR with a linear state cost, by the textbook recursion:
    K_t = (R + B'P B)^-1 B'P A, k_t = (R + B'P B)^-1 B'p,
    P_t = Q + A'P A - A'P B K_t, p_t = l + (A - B K_t)'p  (P, p at t + 1)."""
    P, p = Q_T.copy(), l_T.copy()
    Ks, ks, Ps, ps = [None] * T, [None] * T, [None] * (T + 1), [None] * (T + 1)
    Ps[T], ps[T] = P, p
    for t in range(T - 1, -1, -1):
        S = R + B.T @ P @ B
        K = np.linalg.solve(S, B.T @ P @ A)
        k = np.linalg.solve(S, B.T @ p)
        P_new = Q + A.T @ P @ A - A.T @ P @ B @ K
        p = l + (A - B @ K).T @ p
        P = 0.5 * (P_new + P_new.T)
        Ks[t], ks[t], Ps[t], ps[t] = K, k, P, p
    return np.stack(Ks), np.stack(ks), np.stack(Ps), np.stack(ps)


@pytest.mark.parametrize("n,m", [(1, 1), (3, 2), (4, 1)])
def test_single_agent_gains_match_riccati(rng, make_lq, n, m):
    T = 12
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    X = rng.standard_normal((n, n))
    Q = X @ X.T / n + 0.1 * np.eye(n)
    Y = rng.standard_normal((m, m))
    R = Y @ Y.T / m + 0.5 * np.eye(m)
    Q_T = 2.0 * Q
    l, l_T = rng.standard_normal(n), rng.standard_normal(n)
    game = make_lq(A, B, Q[None], R[None], Q_T[None], (m,), horizon=T, l=l[None], l_T=l_T[None])
    sol = solve_lq_game(game, temperature=0.0)
    K, k, P, p = riccati_lqr(A, B, Q, R, Q_T, l, l_T, T)
    np.testing.assert_allclose(sol.P[0].numpy(), K, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sol.a[0].numpy(), k, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sol.Z[0, :, 0].numpy(), P, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sol.zeta[0, :, 0].numpy(), p, rtol=1e-9, atol=1e-10)
    assert bool(sol.ok.all())


def test_single_agent_long_horizon_matches_dare(rng, make_lq):
    n, m, T = 3, 2, 300
    A = rng.standard_normal((n, n))
    A *= 1.1 / max(abs(np.linalg.eigvals(A)))  # open-loop unstable: control matters
    B = rng.standard_normal((n, m))
    Q = np.diag([1.0, 0.5, 2.0])
    R = np.array([[1.0, 0.2], [0.2, 0.5]])
    game = make_lq(A, B, Q[None], R[None], Q[None], (m,), horizon=T)
    sol = solve_lq_game(game, temperature=0.0)
    X = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_inf = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    np.testing.assert_allclose(sol.P[0, 0].numpy(), K_inf, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(sol.Z[0, 0, 0].numpy(), X, rtol=1e-8, atol=1e-9)
    # The check can fail: the last step's gain (one step from the end, Z_T = Q) is not
    # the stationary one.
    assert np.abs(sol.P[0, T - 1].numpy() - K_inf).max() > 1e-2


def test_batch_of_single_agent_games(rng, make_lq):
    """Two different LQR problems in one batch each match their own Riccati solution."""
    n, m, T = 2, 1, 8
    games, refs = [], []
    for _ in range(2):
        A, B = rng.standard_normal((n, n)), rng.standard_normal((n, m))
        Q, R = np.eye(n), np.array([[0.3]])
        games.append(make_lq(A, B, Q[None], R[None], Q[None], (m,), horizon=T))
        refs.append(riccati_lqr(A, B, Q, R, Q, np.zeros(n), np.zeros(n), T)[0])
    batched = LQGame(
        **{
            k: torch.cat([getattr(g, k) for g in games])
            for k in ("A", "B", "Q", "l", "R", "Q_T", "l_T")
        },
        control_dims=(m,),
    )
    sol = solve_lq_game(batched, temperature=0.0)
    for b in range(2):
        np.testing.assert_allclose(sol.P[b].numpy(), refs[b], rtol=1e-9, atol=1e-11)
