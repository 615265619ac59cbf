"""solve_game on an LQ game (LinearDynamics agents with QuadraticCost) is one LQ solve:
it reproduces solve_lq_game and converges in at most 2 LQ solves."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from madg.game import Agent, Game, LinearDynamics, QuadraticCost
from madg.solve import SolverSettings, solve_game, solve_lq_game, total_costs


def _t(a):
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def build(rng, state_dims, control_dims, horizon):
    """The same game as a madg Game and as the matrices of an LQ game."""
    n, M, N = sum(state_dims), sum(control_dims), len(state_dims)
    As = [np.eye(k) + 0.3 * rng.standard_normal((k, k)) for k in state_dims]
    Bs = [rng.standard_normal((k, m)) for k, m in zip(state_dims, control_dims, strict=True)]
    A, B = scipy.linalg.block_diag(*As), scipy.linalg.block_diag(*Bs)
    cs = np.cumsum([0, *control_dims])
    mats = {"A": A, "B": B, "Q": [], "R": [], "H": [], "q": [], "r": [], "Q_T": [], "q_T": []}
    agents = []
    for i in range(N):
        X = rng.standard_normal((n, n))
        Q = X @ X.T / n + 0.1 * np.eye(n)  # couples the agents' states
        Y = 0.1 * rng.standard_normal((M, M))
        R = Y + Y.T
        W = rng.standard_normal((control_dims[i], control_dims[i]))
        R[cs[i] : cs[i + 1], cs[i] : cs[i + 1]] = W @ W.T + np.eye(control_dims[i])
        H = 0.1 * rng.standard_normal((M, n))
        q, r, q_T = rng.standard_normal(n), rng.standard_normal(M), rng.standard_normal(n)
        Q_T = 2 * Q
        for k, v in zip(("Q", "R", "H", "q", "r", "Q_T", "q_T"), (Q, R, H, q, r, Q_T, q_T),
                        strict=True):
            mats[k].append(v)
        cost = QuadraticCost(Q=_t(Q), R=_t(R), q=_t(q), H=_t(H), r=_t(r), Q_T=_t(Q_T), q_T=_t(q_T))
        agents.append(Agent(LinearDynamics(_t(As[i]), _t(Bs[i])), cost, name=f"a{i}"))
    game = Game(agents=tuple(agents), horizon=horizon, dt=0.1)
    return game, {k: (np.stack(v) if isinstance(v, list) else v) for k, v in mats.items()}


@pytest.mark.parametrize("state_dims,control_dims", [((2, 2), (1, 1)), ((2, 3, 1), (1, 2, 1))])
def test_solve_game_reproduces_solve_lq_game(make_lq, state_dims, control_dims):
    rng = np.random.default_rng(sum(state_dims))
    T = 10
    game, m = build(rng, state_dims, control_dims, T)
    lq = make_lq(m["A"], m["B"], m["Q"], m["R"], m["Q_T"], control_dims, horizon=T,
                 l=m["q"], l_T=m["q_T"], H=m["H"], r=m["r"])
    tau = 0.8
    ref = solve_lq_game(lq, temperature=tau)
    x0 = _t(rng.standard_normal((2, game.state_dim)))

    # Tiny regularization so the comparison can be tight.
    settings = SolverSettings(temperature=tau, control_regularization=1e-13, tolerance=1e-9)
    sol = solve_game(game, x0, settings)
    assert bool(sol.converged.all()) and not bool(sol.failed.any())
    assert int(sol.iterations.max()) <= 2
    for b in range(2):
        torch.testing.assert_close(sol.gains[b], ref.P[0], rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(sol.offsets[b], ref.a[0], rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(sol.covariances[b], ref.covariance[0], rtol=1e-9, atol=1e-11)
        Z0 = sol.value_matrices[b, 0] if sol.value_matrices.ndim == 5 else sol.value_matrices[b]
        torch.testing.assert_close(Z0, ref.Z[0, 0], rtol=1e-9, atol=1e-9)
    # The nominal trajectory is the closed loop of the LQ strategy from each x0.
    x = x0
    for t in range(T):
        torch.testing.assert_close(sol.states[:, t], x, rtol=1e-9, atol=1e-9)
        u = -x @ ref.P[0, t].T - ref.a[0, t]
        torch.testing.assert_close(sol.controls[:, t], u, rtol=1e-9, atol=1e-9)
        x = x @ lq.A[0, t].T + u @ lq.B[0, t].T
    torch.testing.assert_close(sol.states[:, T], x, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(sol.costs, total_costs(game, sol.states, sol.controls))

    # With the default regularization the answer moves by O(1e-6) only.
    sol_default = solve_game(game, x0, SolverSettings(temperature=tau))
    assert int(sol_default.iterations.max()) <= 2
    torch.testing.assert_close(sol_default.gains[0], ref.P[0], rtol=1e-4, atol=1e-5)


def test_lq_game_warm_started_at_the_solution_converges_at_once():
    rng = np.random.default_rng(3)
    game, _ = build(rng, (2, 2), (1, 1), 8)
    x0 = _t(rng.standard_normal((1, 4)))
    sol = solve_game(game, x0, SolverSettings(tolerance=1e-9))
    again = solve_game(game, x0, SolverSettings(tolerance=1e-9), warm_start=sol)
    assert int(again.iterations[0]) == 1 and bool(again.converged[0])
    torch.testing.assert_close(again.gains, sol.gains, rtol=1e-10, atol=1e-12)
    again_u = solve_game(game, x0, SolverSettings(tolerance=1e-9), warm_start=sol.controls)
    assert int(again_u.iterations[0]) == 1
