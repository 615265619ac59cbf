"""Time-invariant N-agent LQ games over a long horizon: the first-step gains are the
stationary feedback-Nash gains, computed here independently of madg.solve.lq.

Game: x+ = A x + sum_j B_j u_j, agent i's stage cost 1/2 x'Q_i x + 1/2 sum_j u_j'R_ij u_j.
With stationary linear strategies u_j = -P_j x, agent i faces the LQR problem
x+ = (A - sum_{j!=i} B_j P_j) x + B_i u_i with state cost Q_i + sum_{j!=i} P_j'R_ij P_j
and control cost R_ii, so a stationary feedback-Nash equilibrium is a fixed point of the
agents' DARE best responses. It satisfies the coupled Riccati equations
  (R_ii + B_i'Z_i B_i) P_i + B_i'Z_i sum_{j!=i} B_j P_j = B_i'Z_i A,
  Z_i = Q_i + sum_j P_j'R_ij P_j + F'Z_i F,   F = A - sum_j B_j P_j,
which the test checks directly on the fixed point before using it.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from madg.solve import solve_lq_game


def _blocks(problem, dims):
    s = problem["starts"]
    Bs = [problem["B"][:, s[i] : s[i + 1]] for i in range(len(dims))]
    Rs = [
        [problem["R"][i, s[j] : s[j + 1], s[j] : s[j + 1]] for j in range(len(dims))]
        for i in range(len(dims))
    ]
    return Bs, Rs


def best_response_nash(A, Bs, Qs, Rs, tol=1e-13, max_sweeps=2000):
    """Stationary feedback-Nash gains by Gauss-Seidel sweeps of DARE best responses;
    values by discrete Lyapunov equations of the closed loop."""
    N, n = len(Bs), A.shape[0]
    P = [np.zeros((B.shape[1], n)) for B in Bs]
    for _ in range(max_sweeps):
        change = 0.0
        for i in range(N):
            others = [j for j in range(N) if j != i]
            Ai = A - sum((Bs[j] @ P[j] for j in others), np.zeros((n, n)))
            Qi = Qs[i] + sum((P[j].T @ Rs[i][j] @ P[j] for j in others), np.zeros((n, n)))
            X = scipy.linalg.solve_discrete_are(Ai, Bs[i], Qi, Rs[i][i])
            Pi = np.linalg.solve(Rs[i][i] + Bs[i].T @ X @ Bs[i], Bs[i].T @ X @ Ai)
            change = max(change, float(np.abs(Pi - P[i]).max()))
            P[i] = Pi
        if change < tol:
            break
    else:
        raise AssertionError("best-response iteration did not converge")
    F = A - sum(Bs[j] @ P[j] for j in range(N))
    Z = [
        scipy.linalg.solve_discrete_lyapunov(
            F.T, Qs[i] + sum(P[j].T @ Rs[i][j] @ P[j] for j in range(N))
        )
        for i in range(N)
    ]
    return P, Z


def coupled_riccati_residual(A, Bs, Qs, Rs, P, Z):
    N = len(Bs)
    F = A - sum(Bs[j] @ P[j] for j in range(N))
    res = 0.0
    for i in range(N):
        BZ = Bs[i].T @ Z[i]
        lhs = (Rs[i][i] + BZ @ Bs[i]) @ P[i] + sum(
            BZ @ Bs[j] @ P[j] for j in range(N) if j != i
        )
        res = max(res, float(np.abs(lhs - BZ @ A).max()))
        rhs = Qs[i] + sum(P[j].T @ Rs[i][j] @ P[j] for j in range(N)) + F.T @ Z[i] @ F
        res = max(res, float(np.abs(Z[i] - rhs).max()))
    return res


@pytest.mark.parametrize(
    "dims,n,seed",
    [((1, 1), 3, 0), ((2, 1), 4, 1), ((1, 1, 1), 4, 2), ((2, 1, 1), 5, 3)],
)
def test_long_horizon_gains_match_stationary_nash(make_lq, random_lq, dims, n, seed):
    rng = np.random.default_rng(seed)
    prob = random_lq(rng, n, dims, coupling=0.2, spectral_radius=1.05)
    A, Qs = prob["A"], list(prob["Q"])
    Bs, Rs = _blocks(prob, dims)
    P_ref, Z_ref = best_response_nash(A, Bs, Qs, Rs)
    assert coupled_riccati_residual(A, Bs, Qs, Rs, P_ref, Z_ref) < 1e-9

    T = 400
    game = make_lq(A, prob["B"], prob["Q"], prob["R"], prob["Q"], dims, horizon=T)
    sol = solve_lq_game(game, temperature=0.0)
    assert bool(sol.ok.all())
    s = prob["starts"]
    for i in range(len(dims)):
        np.testing.assert_allclose(
            sol.P[0, 0, s[i] : s[i + 1]].numpy(), P_ref[i], rtol=1e-7, atol=1e-8
        )
        np.testing.assert_allclose(sol.Z[0, 0, i].numpy(), Z_ref[i], rtol=1e-7, atol=1e-7)

    # The comparison discriminates: ignoring the other agents (each agent's own LQR with
    # the others passive) gives clearly different gains.
    lone = []
    for i in range(len(dims)):
        X = scipy.linalg.solve_discrete_are(A, Bs[i], Qs[i], Rs[i][i])
        lone.append(np.linalg.solve(Rs[i][i] + Bs[i].T @ X @ Bs[i], Bs[i].T @ X @ A))
    gap = max(np.abs(lone[i] - P_ref[i]).max() for i in range(len(dims)))
    assert gap > 1e-2


def test_stationary_check_rejects_wrong_gains(random_lq):
    """Negative control for the independent reference itself: perturbed gains violate
    the coupled Riccati equations."""
    rng = np.random.default_rng(7)
    dims = (1, 1)
    prob = random_lq(rng, 3, dims, coupling=0.2)
    Bs, Rs = _blocks(prob, dims)
    P, Z = best_response_nash(prob["A"], Bs, list(prob["Q"]), Rs)
    P_bad = [P[0] + 1e-3, P[1]]
    assert coupled_riccati_residual(prob["A"], Bs, list(prob["Q"]), Rs, P_bad, Z) > 1e-5
