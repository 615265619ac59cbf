"""General time-varying LQ games (state-control cross terms H, linear terms l and r, joint
control costs R^i): brute-force checks of the returned strategies and values.

For a short horizon, every agent's cost-to-go under the returned strategies is
evaluated by forward rollouts in numpy. Because it is exactly quadratic, central finite
differences (any step) give its exact derivatives, so we check
  (a) value function: grad_x J^i_t(x) = Z^i_t x + zeta^i_t and hess_x J^i_t = Z^i_t;
  (b) feedback Nash: at every step t, every state x, the gradient of J^i_t with respect
      to agent i's own control at step t (the others, and all later steps, following the
      strategies) vanishes, and its Hessian is R^i_ii + B^i'Z^i_{t+1}B^i, positive definite.
(b) at every t is subgame-perfect feedback Nash; perturbed strategies must fail it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from madg.solve import solve_lq_game


def random_general_game(rng, n, dims, T):
    N, M = len(dims), sum(dims)
    starts = np.cumsum([0, *dims])
    A = rng.standard_normal((T, n, n)) / np.sqrt(n) + np.eye(n)
    B = rng.standard_normal((T, n, M)) / np.sqrt(n)
    Q = np.zeros((T, N, n, n))
    R = np.zeros((T, N, M, M))
    for t in range(T):
        for i in range(N):
            X = rng.standard_normal((n, n))
            Q[t, i] = X @ X.T / n
            Y = 0.1 * rng.standard_normal((M, M))
            Rt = Y + Y.T  # indefinite coupling terms in the others' controls
            si = slice(starts[i], starts[i + 1])
            W = rng.standard_normal((dims[i], dims[i]))
            Rt[si, si] = W @ W.T / dims[i] + np.eye(dims[i])
            R[t, i] = Rt
    H = 0.2 * rng.standard_normal((T, N, M, n))
    l = rng.standard_normal((T, N, n))
    r = rng.standard_normal((T, N, M))
    X = rng.standard_normal((N, n, n))
    Q_T = np.einsum("ijk,ilk->ijl", X, X) / n + 0.1 * np.eye(n)
    l_T = rng.standard_normal((N, n))
    return dict(A=A, B=B, Q=Q, R=R, H=H, l=l, r=r, Q_T=Q_T, l_T=l_T, dims=dims,
                starts=starts, T=T)


class Rollout:
    """Forward evaluation of each agent's cost-to-go under strategies u = -P x - a."""

    def __init__(self, g, P, a):
        self.g, self.P, self.a = g, P, a

    def stage(self, i, t, x, u):
        g = self.g
        return (0.5 * x @ g["Q"][t, i] @ x + g["l"][t, i] @ x + 0.5 * u @ g["R"][t, i] @ u
                + u @ g["H"][t, i] @ x + g["r"][t, i] @ u)

    def terminal(self, i, x):
        return 0.5 * x @ self.g["Q_T"][i] @ x + self.g["l_T"][i] @ x

    def cost_to_go(self, i, t, x, own=None, agent=None):
        """J^i_t(x); with ``own``, agent ``agent`` plays ``own`` at step t instead."""
        g, total = self.g, 0.0
        for s in range(t, g["T"]):
            u = -self.P[s] @ x - self.a[s]
            if s == t and own is not None:
                sl = slice(g["starts"][agent], g["starts"][agent + 1])
                u = u.copy()
                u[sl] = own
            total += self.stage(i, s, x, u)
            x = g["A"][s] @ x + g["B"][s] @ u
        return total + self.terminal(i, x)


def fd_grad_hess(f, z, h=0.5):
    """Central differences; exact (to rounding) for a quadratic f."""
    k = z.shape[0]
    E = np.eye(k) * h
    grad = np.array([(f(z + E[j]) - f(z - E[j])) / (2 * h) for j in range(k)])
    hess = np.empty((k, k))
    for j in range(k):
        for m in range(k):
            hess[j, m] = (f(z + E[j] + E[m]) - f(z + E[j] - E[m]) - f(z - E[j] + E[m])
                          + f(z - E[j] - E[m])) / (4 * h * h)
    return grad, hess


def solve_numpy(make_lq, g):
    game = make_lq(g["A"], g["B"], g["Q"], g["R"], g["Q_T"], g["dims"], horizon=g["T"],
                   l=g["l"], l_T=g["l_T"], H=g["H"], r=g["r"])
    sol = solve_lq_game(game, temperature=1.0)
    assert bool(sol.ok.all())
    return sol, sol.P[0].numpy(), sol.a[0].numpy(), sol.Z[0].numpy(), sol.zeta[0].numpy()


def value_errors(g, roll, Z, zeta, rng):
    errs = []
    for t in range(g["T"] + 1):
        x = rng.standard_normal(Z.shape[-1])
        for i in range(len(g["dims"])):
            grad, hess = fd_grad_hess(lambda z, i=i, t=t: roll.cost_to_go(i, t, z), x)
            scale = 1.0 + np.abs(hess).max()
            errs.append(np.abs(grad - (Z[t, i] @ x + zeta[t, i])).max() / scale)
            errs.append(np.abs(hess - Z[t, i]).max() / scale)
    return max(errs)


def foc_errors(g, roll, rng, Z=None, steps=None):
    """Largest relative own-control gradient over steps/agents (and, with Z, the error of
    the own-control Hessian against R^i_ii + B^i'Z^i_{t+1}B^i)."""
    errs, hess_errs = [], []
    n = g["A"].shape[-1]
    for t in range(g["T"]) if steps is None else steps:
        x = rng.standard_normal(n)
        u = -roll.P[t] @ x - roll.a[t]
        for i in range(len(g["dims"])):
            sl = slice(g["starts"][i], g["starts"][i + 1])

            def f(v, i=i, t=t, x=x):
                return roll.cost_to_go(i, t, x, own=v, agent=i)

            grad, hess = fd_grad_hess(f, u[sl])
            scale = 1.0 + np.abs(hess).max()
            errs.append(np.abs(grad).max() / scale)
            assert np.linalg.eigvalsh(0.5 * (hess + hess.T)).min() > 0
            if Z is not None:
                Bi = g["B"][t][:, sl]
                S_ii = g["R"][t, i][sl, sl] + Bi.T @ Z[t + 1, i] @ Bi
                hess_errs.append(np.abs(hess - S_ii).max() / scale)
    return max(errs), (max(hess_errs) if hess_errs else 0.0)


@pytest.mark.parametrize("dims,n,seed", [((2,), 3, 0), ((1, 2), 3, 1), ((1, 1, 2), 4, 2)])
def test_general_lq_game_is_feedback_nash(make_lq, dims, n, seed):
    rng = np.random.default_rng(seed)
    g = random_general_game(rng, n, dims, T=4)
    _, P, a, Z, zeta = solve_numpy(make_lq, g)
    roll = Rollout(g, P, a)
    assert value_errors(g, roll, Z, zeta, rng) < 1e-9
    grad_err, hess_err = foc_errors(g, roll, rng, Z=Z)
    assert grad_err < 1e-9
    assert hess_err < 1e-9


def test_perturbed_strategies_fail_the_brute_force_check(make_lq):
    """Negative controls: a wrong offset or a wrong gain at one step violates that
    agent's first-order condition there, and the values no longer match."""
    rng = np.random.default_rng(3)
    g = random_general_game(rng, 3, (1, 2), T=4)
    _, P, a, Z, zeta = solve_numpy(make_lq, g)

    a_bad = a.copy()
    a_bad[1, 0] += 0.1  # agent 0's offset at step 1
    roll = Rollout(g, P, a_bad)
    assert foc_errors(g, roll, rng, steps=[1])[0] > 1e-3
    assert foc_errors(g, roll, rng, steps=[2, 3])[0] < 1e-9  # later steps unaffected
    assert value_errors(g, roll, Z, zeta, rng) > 1e-3

    P_bad = P.copy()
    P_bad[2, 1:] += 0.05  # agent 1's gain at step 2
    roll = Rollout(g, P_bad, a)
    assert foc_errors(g, roll, rng, steps=[2])[0] > 1e-3


def test_missing_cross_and_linear_terms_are_zero(make_lq):
    """H=None, r=None means zero terms: the same solution as explicit zeros."""
    rng = np.random.default_rng(4)
    g = random_general_game(rng, 3, (1, 1), T=3)
    kw = dict(horizon=3, l=g["l"], l_T=g["l_T"])
    args = (g["A"], g["B"], g["Q"], g["R"], g["Q_T"], g["dims"])
    s0 = solve_lq_game(make_lq(*args, **kw))
    s1 = solve_lq_game(make_lq(*args, H=np.zeros_like(g["H"]), r=np.zeros_like(g["r"]), **kw))
    torch.testing.assert_close(s0.P, s1.P, rtol=0, atol=1e-13)
    torch.testing.assert_close(s0.a, s1.a, rtol=0, atol=1e-13)
    # ...and the terms matter when present.
    s2 = solve_lq_game(make_lq(*args, H=g["H"], r=g["r"], **kw))
    assert (s2.a - s0.a).abs().max() > 1e-2


def test_keep_values_false_changes_nothing_but_the_stored_values(make_lq):
    rng = np.random.default_rng(5)
    g = random_general_game(rng, 3, (1, 2), T=4)
    lq = make_lq(g["A"], g["B"], g["Q"], g["R"], g["Q_T"], g["dims"], horizon=4,
                 l=g["l"], l_T=g["l_T"], H=g["H"], r=g["r"])
    full = solve_lq_game(lq, temperature=0.5)
    lean = solve_lq_game(lq, temperature=0.5, keep_values=False)
    for k in ("P", "a", "covariance", "ok"):
        torch.testing.assert_close(getattr(lean, k), getattr(full, k), rtol=0, atol=0)
    torch.testing.assert_close(lean.Z[:, 0], full.Z[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(lean.zeta[:, 0], full.zeta[:, 0], rtol=0, atol=0)
