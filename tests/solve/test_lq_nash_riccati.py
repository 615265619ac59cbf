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
import scipy.optimize

from madg.solve import solve_lq_game


def _blocks(problem, dims):
    s = problem["starts"]
    Bs = [problem["B"][:, s[i] : s[i + 1]] for i in range(len(dims))]
    Rs = [
        [problem["R"][i, s[j] : s[j + 1], s[j] : s[j + 1]] for j in range(len(dims))]
        for i in range(len(dims))
    ]
    return Bs, Rs


def best_response_nash(A, Bs, Qs, Rs, sweeps=8):
    """Stationary feedback-Nash gains and values, computed independently of madg:
    a few Gauss-Seidel sweeps of DARE best responses (values from discrete Lyapunov
    equations of the closed loop) give a starting point, from which Newton's method
    (scipy.optimize.root) solves the coupled Riccati equations to machine precision."""
    N, n = len(Bs), A.shape[0]
    ms = [B.shape[1] for B in Bs]
    P = [np.zeros((m, n)) for m in ms]
    for _ in range(sweeps):
        for i in range(N):
            others = [j for j in range(N) if j != i]
            Ai = A - sum((Bs[j] @ P[j] for j in others), np.zeros((n, n)))
            Qi = Qs[i] + sum((P[j].T @ Rs[i][j] @ P[j] for j in others), np.zeros((n, n)))
            X = scipy.linalg.solve_discrete_are(Ai, Bs[i], Qi, Rs[i][i])
            P[i] = np.linalg.solve(Rs[i][i] + Bs[i].T @ X @ Bs[i], Bs[i].T @ X @ Ai)
    F = A - sum(Bs[j] @ P[j] for j in range(N))
    Z = [
        scipy.linalg.solve_discrete_lyapunov(
            F.T, Qs[i] + sum(P[j].T @ Rs[i][j] @ P[j] for j in range(N))
        )
        for i in range(N)
    ]

    def unpack(v):
        out_P, out_Z, k = [], [], 0
        for m in ms:
            out_P.append(v[k : k + m * n].reshape(m, n))
            k += m * n
        for _ in range(N):
            out_Z.append(v[k : k + n * n].reshape(n, n))
            k += n * n
        return out_P, out_Z

    def residual(v):
        return np.concatenate([e.ravel() for e in coupled_riccati_equations(A, Bs, Qs, Rs,
                                                                             *unpack(v))])

    v0 = np.concatenate([x.ravel() for x in P + Z])
    # Success is judged by the caller, from the residual of the equations themselves
    # (hybr may report "no further improvement" once at machine precision).
    sol = scipy.optimize.root(residual, v0, method="hybr", options={"xtol": 1e-14})
    return unpack(sol.x)


def coupled_riccati_equations(A, Bs, Qs, Rs, P, Z):
    """Residuals of the stationary coupled Riccati equations (module docstring)."""
    N = len(Bs)
    F = A - sum(Bs[j] @ P[j] for j in range(N))
    out = []
    for i in range(N):
        BZ = Bs[i].T @ Z[i]
        lhs = (Rs[i][i] + BZ @ Bs[i]) @ P[i] + sum(
            (BZ @ Bs[j] @ P[j] for j in range(N) if j != i), np.zeros_like(P[i])
        )
        out.append(lhs - BZ @ A)
        out.append(Z[i] - Qs[i] - sum(P[j].T @ Rs[i][j] @ P[j] for j in range(N)) - F.T @ Z[i] @ F)
    return out


def coupled_riccati_residual(A, Bs, Qs, Rs, P, Z):
    return max(float(np.abs(e).max()) for e in coupled_riccati_equations(A, Bs, Qs, Rs, P, Z))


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

    T = 200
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
