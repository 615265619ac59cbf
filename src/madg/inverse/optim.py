"""Batched BFGS for many small independent problems (one per game), one evaluation of
the loss and its gradient per iteration.

Every game b has its own parameters x_b (P,), inverse-Hessian estimate H_b (P, P),
direction d_b and step length alpha_b. An iteration evaluates every game at its trial
point x_b + alpha_b d_b (one batched call); a game accepts it when the Armijo condition
f(x + s) <= f(x) + c1 g's holds (and the evaluation is well-posed), then updates H_b by
the BFGS formula (Nocedal & Wright, Numerical Optimization, eq. 6.17; H_0 scaled by
s'y / y'y at the first update, eq. 6.20; skipped when s'y <= 0) and takes the new
direction -H_b g_b at alpha = 1; a game that rejects shrinks alpha_b and tries again at
the next iteration. Steps are capped at ``max_step`` (Euclidean, per game).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

#: fun(x (B, P)) -> (loss (B,), gradient (B, P), well-posed (B,) bool)
Objective = Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]


@dataclass(frozen=True)
class BFGSState:
    """Per-game state (batch-first): x, loss f, gradient g, inverse Hessian H, direction
    d, step length alpha, whether H has been scaled (``scaled``), the number of
    accepted steps, and the (P,) mask of the coordinates that move."""

    x: Tensor
    f: Tensor
    g: Tensor
    H: Tensor
    d: Tensor
    alpha: Tensor
    scaled: Tensor
    accepted: Tensor
    mask: Tensor


def _cap(step: Tensor, max_step: float) -> Tensor:
    norm = step.norm(dim=-1, keepdim=True)
    return step * torch.clamp(max_step / norm.clamp(min=1e-300), max=1.0)


def bfgs_start(fun: Objective, x: Tensor, mask: Tensor | None = None,
               first_step: float = 0.1, h0: float | None = None) -> BFGSState:
    """Evaluate at x (B, P) and start at H = I with a first step of length at most
    ``first_step`` along -g (before the scaling of H_0, the gradient's length says
    nothing of the distance to the minimum); or, with ``h0``, at H = h0 I (a known
    inverse-Hessian scale, kept: no eq. 6.20 scaling) with a first step of length 1.
    ``mask`` (P,) bool selects the coordinates that move (the others keep a zero
    direction)."""
    f, g, ok = fun(x)
    f = torch.where(ok, f, torch.full_like(f, float("inf")))
    B, P = x.shape
    mask = torch.ones(P, dtype=torch.bool) if mask is None else mask.bool()
    m = mask.to(x)
    eye = torch.eye(P, dtype=x.dtype).expand(B, P, P) * (m.view(1, P, 1) * m.view(1, 1, P))
    if h0 is not None:
        eye = eye * h0
    g = torch.where(ok.view(-1, 1), g, torch.zeros_like(g)) * m
    d = -(eye @ g.unsqueeze(-1)).squeeze(-1)
    alpha = torch.clamp(first_step / d.norm(dim=-1).clamp(min=1e-300), max=1.0)
    if h0 is not None:
        alpha = torch.ones_like(alpha)
    scaled = torch.full((B,), h0 is not None, dtype=torch.bool)
    return BFGSState(x, f, g, eye, d, alpha, scaled,
                     torch.zeros(B, dtype=torch.long), mask)


def bfgs_reevaluate(fun: Objective, state: BFGSState) -> BFGSState:
    """Re-evaluate at the current points after the objective changed (keeping H)."""
    f, g, ok = fun(state.x)
    f = torch.where(ok, f, torch.full_like(f, float("inf")))
    g = torch.where(ok.view(-1, 1), g, torch.zeros_like(g)) * state.mask.to(g)
    d = -(state.H @ g.unsqueeze(-1)).squeeze(-1)
    return replace(state, f=f, g=g, d=d, alpha=torch.ones_like(state.alpha))


def bfgs_iteration(fun: Objective, state: BFGSState, max_step: float = 1.0,
                   c1: float = 1e-4, shrink: float = 0.3) -> BFGSState:
    """One batched iteration (see the module docstring)."""
    s = _cap(state.alpha.unsqueeze(-1) * state.d, max_step)
    ft, gt, ok = fun(state.x + s)
    gt = gt * state.mask.to(gt)
    slope = (state.g * s).sum(-1)
    accept = ok & torch.isfinite(ft) & torch.isfinite(gt).all(-1) & (
        ft <= state.f + c1 * slope) & (s.norm(dim=-1) > 0)
    y = gt - state.g
    sy = (s * y).sum(-1)
    yy = (y * y).sum(-1)
    update = accept & (sy > 1e-12 * s.norm(dim=-1) * y.norm(dim=-1).clamp(min=1e-300))
    sy_safe = torch.where(update, sy, torch.ones_like(sy))
    # Nocedal & Wright eq. 6.20: scale H_0 before the first update.
    gamma = torch.where(update & ~state.scaled, sy_safe / yy.clamp(min=1e-300),
                        torch.ones_like(sy))
    H = state.H * gamma.view(-1, 1, 1)
    rho = (1.0 / sy_safe).view(-1, 1, 1)
    P = s.shape[-1]
    eye = torch.eye(P, dtype=s.dtype)
    V = eye - rho * s.unsqueeze(-1) * y.unsqueeze(-2)
    H_new = V @ H @ V.transpose(-1, -2) + rho * s.unsqueeze(-1) * s.unsqueeze(-2)
    H = torch.where(update.view(-1, 1, 1), H_new, state.H)
    x = torch.where(accept.view(-1, 1), state.x + s, state.x)
    f = torch.where(accept, ft, state.f)
    g = torch.where(accept.view(-1, 1), gt, state.g)
    d_new = -(H @ g.unsqueeze(-1)).squeeze(-1)
    # A direction that is not a descent direction (H lost definiteness numerically)
    # falls back to steepest descent.
    descent = (d_new * g).sum(-1) < 0
    d_new = torch.where(descent.view(-1, 1), d_new, -g)
    d = torch.where(accept.view(-1, 1), d_new, state.d)
    alpha = torch.where(accept, torch.ones_like(state.alpha), state.alpha * shrink)
    return BFGSState(x, f, g, H, d, alpha, state.scaled | update,
                     state.accepted + accept.long(), state.mask)
