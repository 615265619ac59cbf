"""The equilibrium likelihood of demonstrations under the learned game cost.

Reference note (inverse-games.md) Sec. 1: expand the game around the demonstration
(x_bar, u_bar): the dynamics to first order (A_t, B_t), every agent's cost to second order
(:meth:`madg.learn.game_cost.GameCostNet.expansion`, forward-mode derivatives of the
networks), solve the LQ game once with the ECE recursion (madg's LQ recursion in the
graph: on the CPU the compiled pass with its compiled adjoint,
:func:`madg.solve.compiled_lq.solve_lq_compiled`, else autograd through its torch pass;
so gradients flow to the cost, the embeddings and a learned dynamics model), and score
each agent's demonstrated control, du = 0, under its ECE Gaussian policy
N(-a_t, Sigma_t), Sigma = tau (S^ii)^-1:

    log p_{t,i} = -1/(2 tau) a' S^ii a + 1/2 log det S^ii - m/2 log(2 pi tau).

Well-posedness: R^ii is positive definite by construction, but S^ii = R^ii + B^i'Z^iB^i
is not where the learned state Hessians make Z^i indefinite. Such games are solved
again with the Levenberg-Marquardt shift Q + mu I (mu = ``shifts``, the first that makes
every S^ii positive definite); the likelihood (and its gradient) is then that of the
regularised game, and games ill-posed at every shift are reported (``ok`` False) with
log p = 0, so callers skip them instead of meeting a NaN.

It is the generic :func:`madg.solve.likelihood.equilibrium_log_likelihood` (which
expands any callable cost by autodiff) specialised to the learned cost's exact
forward-mode expansion, which is several times faster for training; the two agree on
the same game (tested, with the solver's convexification off).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from madg.learn.game_cost import GameCostNet
from madg.solve.compiled_lq import compiled_lq_serves, solve_lq_compiled
from madg.solve.differentiable import solve_lq_autograd
from madg.solve.lq import LQGame, LQSolution, solve_lq_game

Jacobians = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]
"""Per-agent dynamics Jacobians: (x (S, n), u (S, m)) -> (df/dx (S, n, n), df/du (S, n, m))."""


@dataclass(frozen=True)
class GameLikelihood:
    """Attributes:
        log_prob: (B, T, N) log-density of each agent's demonstrated control per step
            (0 where the game is not ok).
        ok: (B,) the (possibly shifted) LQ game was well posed.
        shift: (B,) the state-Hessian shift mu used (0: none).
    """

    log_prob: Tensor
    ok: Tensor
    shift: Tensor


def _block_diagonal(blocks: Tensor) -> Tensor:
    """(S, N, r, c) per-agent blocks -> (S, N r, N c) block-diagonal joint matrix."""
    S, N, r, c = blocks.shape
    out = blocks.new_zeros(S, N, N, r, c)
    ar = torch.arange(N, device=blocks.device)
    out[:, ar, ar] = blocks
    return out.permute(0, 1, 3, 2, 4).reshape(S, N * r, N * c)


def lq_expansion(
    net: GameCostNet,
    jacobians: Jacobians,
    states: Tensor,
    controls: Tensor,
    embeddings: Tensor,
    goals: Tensor | None = None,
    anchors: Tensor | None = None,
) -> LQGame:
    """The LQ game (deviation coordinates) of the learned game around the
    demonstration: states (B, T+1, N, n), controls (B, T, N, m), embeddings (B, N, d),
    goals (B, N, 2) or None, anchors (B, N, n) (the episodes' first states, for an
    anchored cost) or None."""
    B, T1, N, n = states.shape
    T, m = T1 - 1, controls.shape[-1]
    d = embeddings.shape[-1]
    BT = B * T
    x = states[:, :T].reshape(BT, N, n)
    u = controls.reshape(BT, N, m)
    e = embeddings.unsqueeze(1).expand(B, T, N, d).reshape(BT, N, d)
    g = None if goals is None else goals.unsqueeze(1).expand(B, T, N, 2).reshape(BT, N, 2)
    a = None if anchors is None else anchors.unsqueeze(1).expand(B, T, N, n).reshape(BT, N, n)
    run = net.expansion(x, u, e, g, a)
    end = net.expansion(states[:, T], None, embeddings, goals, anchors)
    Ai, Bi = jacobians(x.reshape(BT * N, n), u.reshape(BT * N, m))
    A = _block_diagonal(Ai.reshape(BT, N, n, n)).reshape(B, T, N * n, N * n)
    Bm = _block_diagonal(Bi.reshape(BT, N, n, m)).reshape(B, T, N * n, N * m)
    ar = torch.arange(N, device=states.device)
    R = run.control_hessian.new_zeros(BT, N, N, N, m, m)
    R[:, ar, ar, ar] = run.control_hessian
    R = R.permute(0, 1, 2, 4, 3, 5).reshape(B, T, N, N * m, N * m)
    assert run.control_gradient is not None
    r = run.control_gradient.new_zeros(BT, N, N, m)
    r[:, ar, ar] = run.control_gradient
    return LQGame.trusted(
        A=A,
        B=Bm,
        Q=run.state_hessian.reshape(B, T, N, N * n, N * n),
        l=run.state_gradient.reshape(B, T, N, N * n),
        R=R,
        r=r.reshape(B, T, N, N * m),
        Q_T=end.state_hessian,
        l_T=end.state_gradient,
        control_dims=(m,) * N,
    )


def _shifted(lq: LQGame, index: Tensor, mu: float) -> LQGame:
    n = lq.Q.shape[-1]
    eye = torch.eye(n, dtype=lq.Q.dtype, device=lq.Q.device)
    assert lq.r is not None
    return LQGame.trusted(
        A=lq.A[index], B=lq.B[index], Q=lq.Q[index] + mu * eye, l=lq.l[index],
        R=lq.R[index], r=lq.r[index], Q_T=lq.Q_T[index] + mu * eye, l_T=lq.l_T[index],
        control_dims=lq.control_dims,
    )


def _solve(lq: LQGame, temperature: float) -> LQSolution:
    """The LQ pass: where a graph is needed, the compiled pass with its compiled adjoint
    on the CPU, else written for autograd (O(T) backward); without a graph the solver's
    (compiled where it serves)."""
    if torch.is_grad_enabled() and any(
        v is not None and v.requires_grad for v in (lq.A, lq.B, lq.Q, lq.l, lq.R, lq.r,
                                                   lq.Q_T, lq.l_T)):
        return solve_lq_compiled(lq) if compiled_lq_serves(lq) else solve_lq_autograd(lq)
    return solve_lq_game(lq, temperature, check=False, keep_values=False, covariance=False)


def lq_log_likelihood(
    lq: LQGame, temperature: float = 1.0, shifts: Sequence[float] = (1e-2, 1e-1, 1.0, 10.0),
    control_noise: float = 0.0,
) -> GameLikelihood:
    """log p of du = 0 under the ECE policies of the LQ game (module docstring); with
    ``control_noise`` sigma > 0, under N(-a, tau (S^ii)^-1 + sigma^2 I): the demonstrated
    controls observed with noise of std sigma, which bounds each entry's curvature by
    1 / sigma^2 where the equilibrium's own covariance collapses."""
    N = lq.num_agents
    m = lq.control_dims[0]
    sol = _solve(lq, temperature)
    a, own, ok = sol.a, sol.own_hessian, sol.ok
    shift = torch.zeros(ok.shape, dtype=lq.A.dtype, device=lq.A.device)
    for mu in shifts:
        bad = torch.nonzero(~ok).flatten()
        if bad.numel() == 0:
            break
        sub = _solve(_shifted(lq, bad, mu), temperature)
        a = a.index_copy(0, bad, sub.a)
        own = own.index_copy(0, bad, sub.own_hessian)
        ok = ok.index_copy(0, bad, sub.ok)
        shift = shift.index_copy(0, bad, torch.full_like(shift[bad], mu))
    B, T = a.shape[:2]
    ar = torch.arange(N, device=a.device)
    blocks = own.reshape(B, T, N, m, N, m)[:, :, ar, :, ar].permute(1, 2, 0, 3, 4)
    ai = a.reshape(B, T, N, m)
    # Keep the arithmetic finite for games that stay ill-posed (masked below).
    eye = torch.eye(m, dtype=a.dtype, device=a.device)
    okb = ok[:, None, None, None, None]
    blocks = torch.where(okb, blocks, eye)
    ai = torch.where(ok[:, None, None, None], ai, torch.zeros_like(ai))
    L, info = torch.linalg.cholesky_ex(blocks)
    tau = temperature
    if control_noise > 0:  # C = tau S^-1 + sigma^2 I
        C = tau * torch.cholesky_inverse(L) + control_noise ** 2 * eye
        Lc, info_c = torch.linalg.cholesky_ex(C)
        info = info | info_c
        logdet_c = 2.0 * torch.log(torch.diagonal(Lc, dim1=-2, dim2=-1)).sum(-1)
        sol_a = torch.cholesky_solve(ai.unsqueeze(-1), Lc)
        quad = (ai.unsqueeze(-2) @ sol_a).squeeze(-1).squeeze(-1)
        lp = -0.5 * quad - 0.5 * logdet_c - 0.5 * m * math.log(2 * math.pi)
    else:
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        quad = (ai.unsqueeze(-2) @ blocks @ ai.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        lp = -0.5 * quad / tau + 0.5 * logdet - 0.5 * m * math.log(2 * math.pi * tau)
    good = ok & (info == 0).flatten(1).all(1) & torch.isfinite(lp).flatten(1).all(1)
    lp = torch.where(good[:, None, None], lp, torch.zeros_like(lp))
    return GameLikelihood(log_prob=lp, ok=good, shift=shift)


def game_log_likelihood(
    net: GameCostNet,
    jacobians: Jacobians,
    states: Tensor,
    controls: Tensor,
    embeddings: Tensor,
    goals: Tensor | None = None,
    temperature: float = 1.0,
    control_noise: float = 0.0,
    anchors: Tensor | None = None,
) -> GameLikelihood:
    """The equilibrium log-likelihood (B, T, N) of demonstrations states (B, T+1, N, n),
    controls (B, T, N, m) under the learned game with embeddings (B, N, d) (``control_noise``:
    :func:`lq_log_likelihood`; ``anchors``: :func:`lq_expansion`)."""
    lq = lq_expansion(net, jacobians, states, controls, embeddings, goals, anchors)
    return lq_log_likelihood(lq, temperature, control_noise=control_noise)
