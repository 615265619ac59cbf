"""Regularization of the expansion: projection of Hessians onto the PSD cone and the
Levenberg-Marquardt shift of each agent's state Hessians."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from madg.solve.lq import LQGame, LQSolution, homogeneous_stage, solve_lq_game
from madg.solve.shift import raised_shift


def project_psd2(h: Tensor) -> Tensor:
    """Closed-form projection of symmetric 2x2 matrices (..., 2, 2) onto the PSD cone."""
    a, b, c = h[..., 0, 0], h[..., 0, 1], h[..., 1, 1]
    m = 0.5 * (a + c)
    rad = torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    lo, hi = m - rad, m + rad
    eye = torch.eye(2, dtype=h.dtype, device=h.device)
    # h+ = lambda_+ (h - lambda_- I) / (lambda_+ - lambda_-) when the signs differ.
    top = (hi / torch.clamp(2 * rad, min=1e-300))[..., None, None] * (h - lo[..., None, None] * eye)
    out = torch.where((hi <= 0)[..., None, None], torch.zeros_like(h), top)
    return torch.where((lo >= 0)[..., None, None], h, out)


class PSDClip(torch.autograd.Function):
    """A_+ = V max(L, 0) V' of symmetric matrices A = V L V' (..., d, d), with the
    derivative of a matrix function (Daleckii-Krein): dA_+ = V (F o (V' dA V)) V', F_ij
    the divided difference (f(l_i) - f(l_j)) / (l_i - l_j) of f = max(., 0), and f' (1
    above 0, else 0: at an eigenvalue of exactly 0, a kink, the side below) where
    l_i = l_j. Exact wherever no eigenvalue is 0, repeated or not. Autograd through
    ``eigh`` instead differentiates the eigenvectors, 1 / (l_i - l_j): NaN for the
    repeated eigenvalues of any cost that ignores some coordinates (a pairwise cost's
    Hessian over the other agents' velocities is zero)."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, a: Tensor) -> Tensor:
        w, V = torch.linalg.eigh(a)
        ctx.save_for_backward(w, V)
        return (V * w.clamp(min=0.0).unsqueeze(-2)) @ V.transpose(-1, -2)

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, g: Tensor) -> Tensor:
        w, V = ctx.saved_tensors  # type: ignore[attr-defined]
        f = w.clamp(min=0.0)
        dw = w.unsqueeze(-1) - w.unsqueeze(-2)
        scale = 1.0 + w.abs().amax(-1, keepdim=True).unsqueeze(-1)
        close = dw.abs() <= 1e-12 * scale
        slope = (w > 0).to(w.dtype)
        F = torch.where(close, 0.5 * (slope.unsqueeze(-1) + slope.unsqueeze(-2)),
                        (f.unsqueeze(-1) - f.unsqueeze(-2)) / torch.where(close, 1.0, dw))
        Vt = V.transpose(-1, -2)
        gs = 0.5 * (g + g.transpose(-1, -2))
        return V @ (F * (Vt @ gs @ V)) @ Vt


def project_psd(M_: Tensor, floor: float) -> Tensor:
    """Eigenvalue-clip symmetric matrices (..., d, d) to >= floor, only where needed."""
    d = M_.shape[-1]
    flat = M_.reshape(-1, d, d)
    eye = torch.eye(d, dtype=M_.dtype, device=M_.device)
    # A shifted Cholesky is a cheap test of lambda_min > floor - tol; the tolerance lets
    # exactly singular PSD blocks (costs independent of some coordinates) pass.
    tol = 1e-9 * (1.0 + flat.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
    _, info = torch.linalg.cholesky_ex(flat - (floor - tol)[:, None, None] * eye)
    bad = torch.nonzero(info != 0).flatten()
    if bad.numel() == 0:
        return M_
    sub = flat.index_select(0, bad)
    w, V = torch.linalg.eigh(sub)
    fixed = (V * w.clamp(min=floor).unsqueeze(-2)) @ V.transpose(-1, -2)
    out = flat.clone()
    out.index_copy_(0, bad, fixed)
    return out.reshape(M_.shape)


def shift_regularize(lq: LQGame, mu: Tensor) -> LQGame:
    """Levenberg-Marquardt shift: each agent's state Hessians (stage and terminal) + mu_b I
    for game b. Gradients are untouched, so a fixed point of the iteration still
    satisfies every agent's first-order conditions."""
    C = homogeneous_stage(lq).clone()
    n = lq.Q.shape[-1]
    eye_n = torch.eye(n, dtype=C.dtype, device=C.device)
    C[..., :n, :n] += mu.view(-1, 1, 1, 1, 1) * eye_n
    Q_T = lq.Q_T + mu.view(-1, 1, 1, 1) * eye_n
    pattern = lq.pattern
    if pattern is not None:
        pattern = pattern.copy()
        pattern[:, np.arange(n), np.arange(n)] = True
    return LQGame.from_stage(lq.A, lq.B, C, Q_T, lq.l_T, lq.control_dims, pattern)


def solve_regularized(
    lq: LQGame, mu: Tensor, temperature: float, max_increases: int
) -> tuple[LQSolution, Tensor]:
    """Solve the LQ game with the smallest shift mu_b * 10^k (k = 0, 1, ..,
    ``max_increases``; from 1e-3 where mu_b = 0) that makes every agent's problem
    well-posed; returns the solution (gains and values only: no covariances, values of
    step 0) and the shifts used."""
    mu = mu.clone()
    base = lq if bool((mu == 0).all()) else shift_regularize(lq, mu)
    sol = solve_lq_game(base, temperature, check=False, keep_values=False, covariance=False)
    for _ in range(max_increases):
        bad = torch.nonzero(~sol.ok).flatten()
        if bad.numel() == 0:
            break
        mu[bad] = raised_shift(mu[bad])
        sub = solve_lq_game(
            shift_regularize(lq.select(bad), mu[bad]),
            temperature,
            check=False,
            keep_values=False,
            covariance=False,
        )
        sol = sol.replace_games(bad, sub)
    return sol, mu
