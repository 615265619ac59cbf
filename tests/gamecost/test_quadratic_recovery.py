"""A quadratic learned cost trained by the equilibrium likelihood recovers the true
costs of an LQ game (issue 12, "tests it must have").

Two agents, each a 1-D double integrator (n = 2, m = 1), with true costs

    c_i = 1/2 x' Q_i x + 1/2 R_i u_i^2,   c_i,T = 1/2 x_T' Q_i x_T,

1/2 x' Q_i x = 1/2 x_i' S_i x_i + 1/2 (x_j - x_i)' P_i (x_j - x_i): the learned game cost's
structure (a self term and a pair term in the relative state, Eq. (1) of
madg.learn.game_cost) made quadratic. Demonstrations are ECE samples (temperature 1):
u_t = -P_t x_t - a_t + Sigma_t^(1/2) eps. The learned cost has the same form with
S_i = L L', P_i = L' L'' (2 x 2 each) and R_i = exp(rho_i); it is fitted by
madg's equilibrium likelihood (:func:`madg.learn.game_likelihood.lq_log_likelihood`, the
expansion around each demonstration: l = Q x_bar, r = R u_bar) and compared with the
truth as the cosine of the normalised stacked matrices (Q_1, R_1, Q_2, R_2)."""

from __future__ import annotations

import torch
from torch import Tensor

from madg.learn.game_likelihood import lq_log_likelihood
from madg.solve.lq import LQGame, solve_lq_game

DT, T, N, n, m = 0.2, 10, 2, 2, 1


def _dynamics(B: int) -> tuple[Tensor, Tensor]:
    a = torch.tensor([[1.0, DT], [0.0, 1.0]])
    b = torch.tensor([[0.5 * DT * DT], [DT]])
    A = torch.block_diag(a, a).expand(B, T, 4, 4)
    Bm = torch.block_diag(b, b).expand(B, T, 4, 2)
    return A, Bm


def _joint_Q(S: Tensor, P: Tensor) -> Tensor:
    """(N, 4, 4) joint state Hessians of self terms S (N, 2, 2) and pair terms P (N, 2,
    2) in the relative state x_j - x_i (joint state (p1, v1, p2, v2))."""
    out = []
    for i in range(N):
        E_self = torch.zeros(2, 4)
        E_self[:, 2 * i: 2 * i + 2] = torch.eye(2)
        E_rel = torch.zeros(2, 4)
        E_rel[:, 2 * (1 - i): 2 * (1 - i) + 2] = torch.eye(2)
        E_rel[:, 2 * i: 2 * i + 2] = -torch.eye(2)
        out.append(E_self.T @ S[i] @ E_self + E_rel.T @ P[i] @ E_rel)
    return torch.stack(out)


def _true_costs() -> tuple[Tensor, Tensor]:
    """Q (N, 4, 4), R (N,): agent 1 stays near the origin, slow, close to agent 2's
    position; agent 2 likewise, and matches agent 1's velocity."""
    S = torch.stack([torch.diag(torch.tensor([2.0, 0.5])),
                     torch.tensor([[1.0, 0.3], [0.3, 1.0]])])
    P = torch.stack([torch.diag(torch.tensor([0.8, 0.0])),
                     torch.diag(torch.tensor([0.4, 0.6]))])
    # x5: firmer agents, less ECE noise for the same gains (a sharper likelihood)
    return 5.0 * _joint_Q(S, P), 5.0 * torch.tensor([0.5, 1.5])


def _joint_R(R: Tensor, B: int) -> Tensor:
    """(B, T, N, M, M): agent i pays R_i for its own control only."""
    out = R.new_zeros(N, N * m, N * m)
    out[0, 0, 0], out[1, 1, 1] = R[0], R[1]
    return out.expand(B, T, N, N * m, N * m)


def _game(Q: Tensor, R: Tensor, B: int, l: Tensor | None = None, r: Tensor | None = None,
          l_T: Tensor | None = None) -> LQGame:
    A, Bm = _dynamics(B)
    return LQGame(A=A, B=Bm, Q=Q.expand(B, T, N, 4, 4), R=_joint_R(R, B),
                  l=l if l is not None else Q.new_zeros(B, T, N, 4),
                  r=r if r is not None else Q.new_zeros(B, T, N, N * m),
                  Q_T=Q.expand(B, N, 4, 4),
                  l_T=l_T if l_T is not None else Q.new_zeros(B, N, 4),
                  control_dims=(m,) * N)


def _demonstrations(E: int, seed: int) -> tuple[Tensor, Tensor]:
    """ECE samples of the true game: states (E, T+1, 4), controls (E, T, 2)."""
    g = torch.Generator().manual_seed(seed)
    Q, R = _true_costs()
    sol = solve_lq_game(_game(Q, R, 1), temperature=1.0)
    assert sol.covariance is not None
    chol = torch.linalg.cholesky(sol.covariance[0])  # (T, M, M)
    A, Bm = _dynamics(1)
    x = torch.cat([2.0 * torch.randn(E, 1, generator=g), torch.randn(E, 1, generator=g),
                   2.0 * torch.randn(E, 1, generator=g), torch.randn(E, 1, generator=g)], -1)
    xs, us = [x], []
    for t in range(T):
        u = -x @ sol.P[0, t].T - sol.a[0, t] + torch.randn(E, 2, generator=g) @ chol[t].T
        x = x @ A[0, t].T + u @ Bm[0, t].T
        xs.append(x)
        us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


def _log_likelihood(Q: Tensor, R: Tensor, xs: Tensor, us: Tensor) -> Tensor:
    """Mean log p of the demonstrated controls under the ECE of the game expanded
    around them (the same likelihood that trains the learned game cost)."""
    E = xs.shape[0]
    l = torch.einsum("nij,etj->etni", Q, xs[:, :T])
    r = torch.zeros(E, T, N, N * m, dtype=Q.dtype)
    r[:, :, 0, 0], r[:, :, 1, 1] = R[0] * us[:, :, 0], R[1] * us[:, :, 1]
    l_T = torch.einsum("nij,ej->eni", Q, xs[:, T])
    lik = lq_log_likelihood(_game(Q, R, E, l, r, l_T), temperature=1.0)
    assert bool(lik.ok.all())
    return lik.log_prob.mean()


def _start() -> tuple[Tensor, Tensor]:
    """Cholesky factors of S = I and P = I / 2 (built at call time: float64 in tests)."""
    return torch.eye(2).repeat(N, 1, 1), (0.5 ** 0.5) * torch.eye(2).repeat(N, 1, 1)


def _start_costs() -> tuple[Tensor, Tensor]:
    Ls, Lp = _start()
    return _joint_Q(Ls @ Ls.mT, Lp @ Lp.mT), torch.ones(N)


def _fit(xs: Tensor, us: Tensor, steps: int = 60) -> tuple[Tensor, Tensor]:
    """Maximum likelihood of the quadratic cost, from S = I, P = I / 2, R = 1."""
    Ls, Lp = (v.requires_grad_(True) for v in _start())
    rho = torch.zeros(N, requires_grad=True)
    tril = torch.tril(torch.ones(2, 2))

    def costs() -> tuple[Tensor, Tensor]:
        a, b = Ls * tril, Lp * tril
        return _joint_Q(a @ a.mT, b @ b.mT), rho.exp()

    opt = torch.optim.LBFGS([Ls, Lp, rho], lr=1.0, max_iter=steps, tolerance_grad=1e-9,
                            tolerance_change=1e-12, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = -_log_likelihood(*costs(), xs, us)
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return costs()


def _cosine(Q: Tensor, R: Tensor, Q0: Tensor, R0: Tensor) -> float:
    a = torch.cat([Q.flatten(), R])
    b = torch.cat([Q0.flatten(), R0])
    return float(a @ b / (a.norm() * b.norm()))


def test_a_quadratic_learned_cost_recovers_the_true_lq_cost() -> None:
    assert torch.get_default_dtype() == torch.float64
    Q0, R0 = _true_costs()
    xs, us = _demonstrations(E=400, seed=0)
    Q, R = _fit(xs, us)
    cos = _cosine(Q, R, Q0, R0)
    assert cos >= 0.99, cos
    # each agent's own cost too (the normalisation is over both agents above)
    for i in range(N):
        assert _cosine(Q[i], R[i:i + 1], Q0[i], R0[i:i + 1]) >= 0.99
    # the fitted cost is at least as likely as the truth (it is the maximiser)
    assert float(_log_likelihood(Q, R, xs, us)) >= float(_log_likelihood(Q0, R0, xs, us)) - 1e-6
    # negative control: the start of the fit is far from the truth
    assert _cosine(*_start_costs(), Q0, R0) < 0.95


def test_a_wrong_cost_is_less_likely_than_the_true_one() -> None:
    """Negative control of the likelihood used above: swapping the agents' costs
    lowers the likelihood of the demonstrations."""
    Q0, R0 = _true_costs()
    xs, us = _demonstrations(E=300, seed=1)
    swap = torch.tensor([[0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]],
                        dtype=torch.float64)
    Qs = swap @ Q0.flip(0) @ swap
    assert float(_log_likelihood(Qs, R0.flip(0), xs, us)) < float(
        _log_likelihood(Q0, R0, xs, us)) - 0.05
