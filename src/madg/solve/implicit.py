"""Gradients of :func:`madg.solve.solve_game` solutions by implicit differentiation of the
converged iLQ fixed point (the mathematics and where it is exact: docs/solver.md,
"Differentiating the equilibrium").

With z = (x_bar, u_bar) the nominal trajectory and theta every parameter (x0, private
parameters, tensors of costs and dynamics, nn.Module parameters), one full iLQ step is

    F(z, theta) = rollout from x0 of u_t = u_bar_t - P_t (x_t - x_bar_t) - a_t,

(P, a) the ECE/feedback-Nash solution of the game's LQ approximation at z (torch
expansion, :mod:`madg.solve.differentiable`; the forward solver's projection, control floor
and state shift). The converged equilibrium is a fixed point z* = F(z*, theta), so

    dz*/dtheta = (I - dF/dz)^-1 dF/dtheta,

and a loss g = dL/dz* pulls back to theta as w' dF/dtheta with the adjoint w solving
w = g + (dF/dz)' w: a few fixed-point iterations of vector-Jacobian products through F
(deep equilibrium models, Bai, Kolter & Koltun 2019). For LQ games dF/dz = 0 and the first
iterate is exact. The forward solve keeps its compiled path; only F is evaluated in torch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.differentiable import differentiable_expansion, solve_regularized
from madg.solve.ilq import GameSolution, SolverSettings, solve_game, total_costs
from madg.solve.lq import ece_covariance


@dataclass(frozen=True)
class AdjointSettings:
    """How the backward pass of :func:`solve_game_differentiable` solves its adjoint."""

    iterations: int = 30
    """Most fixed-point iterations w <- g + (dF/dz)' w per backward pass."""
    tolerance: float = 1e-12
    """Stop when every game's update is below this, relative to its |g| (inf-norm)."""
    policies: bool = True
    """Also differentiate the gains, offsets, covariances and values (one more torch
    expansion and LQ solve at the equilibrium); else those fields are detached."""


def _tensors(obj: Any, depth: int = 0) -> list[Tensor]:
    """Tensors held by a cost or dynamics model (module parameters, dataclass fields,
    a feature cost's features), two levels deep."""
    if isinstance(obj, Tensor):
        return [obj]
    if isinstance(obj, torch.nn.Module):
        return list(obj.parameters())
    if depth > 2:
        return []
    out: list[Tensor] = []
    if isinstance(obj, (tuple, list)):
        for v in obj:
            out += _tensors(v, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            out += _tensors(getattr(obj, f.name), depth + 1)
    return out


def needs_gradient(game: Game, x0: Tensor) -> bool:
    """Whether a solve of (game, x0) must be differentiable: grad mode is on and x0, a
    private parameter or a tensor of some cost or dynamics requires gradients."""
    if not torch.is_grad_enabled():
        return False
    if isinstance(x0, Tensor) and x0.requires_grad:
        return True
    if any(v.requires_grad for p in game.params for v in p.values()):
        return True
    return any(
        t.requires_grad for a in game.agents for m in (a.cost, a.dynamics) for t in _tensors(m)
    )


def _detached_game(game: Game) -> Game:
    return game.with_params([{k: v.detach() for k, v in p.items()} for p in game.params])


def ilq_map(
    game: Game, x0: Tensor, x: Tensor, u: Tensor, settings: SolverSettings,
    shift: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """One full iLQ step F: the closed-loop rollout from x0 (B, n) of the LQ solution at the
    nominal (x (B, T+1, n), u (B, T, M)); returns the new states, controls and the state
    shift used (B,). Differentiable in x0, x, u and every parameter of the game."""
    lq, _ = differentiable_expansion(game, x, u, settings)
    reg = solve_regularized(lq, settings, mu=shift)
    P, a = reg.solution.P, reg.solution.a
    xs, us = [x0], []
    xt = x0
    for t in range(u.shape[1]):
        ut = u[:, t] - (P[:, t] @ (xt - x[:, t]).unsqueeze(-1)).squeeze(-1) - a[:, t]
        xt = game.step(xt, ut)
        us.append(ut)
        xs.append(xt)
    return torch.stack(xs, 1), torch.stack(us, 1), reg.shift


class _AdjointHook:
    """The backward hook on the equilibrium: g -> w = g + (dF/dz)' w, by iteration."""

    def __init__(self, zF: Tensor, z0: Tensor, adjoint: AdjointSettings) -> None:
        self.zF, self.z0, self.adjoint = zF, z0, adjoint
        self.iterations = 0
        self.residual = float("nan")

    def __call__(self, g: Tensor) -> Tensor:
        w = g
        scale = g.abs().amax(1).clamp(min=1e-300)
        for k in range(self.adjoint.iterations):
            (jw,) = torch.autograd.grad(self.zF, self.z0, w, retain_graph=True)
            new = g + jw
            step = ((new - w).abs().amax(1) / scale)
            w = new
            self.iterations, self.residual = k + 1, float(step.max())
            if self.residual <= self.adjoint.tolerance:
                break
        # Games whose adjoint did not settle to a finite value get the one-step gradient.
        return torch.where(torch.isfinite(w).all(1, keepdim=True), w, g)


def solve_game_differentiable(
    game: Game,
    x0: Tensor,
    settings: SolverSettings | None = None,
    warm_start: GameSolution | Tensor | None = None,
    adjoint: AdjointSettings | None = None,
) -> GameSolution:
    """:func:`madg.solve.solve_game` whose result is differentiable in x0, the private
    parameters and every tensor or nn.Module parameter of the costs and dynamics.

    The forward solve runs as usual (compiled where it applies) on detached inputs; the
    states and controls are then one differentiable iLQ step F from the equilibrium, with
    a hook that turns the incoming gradient g into the adjoint w = (I - dF/dz)^-T g. Exact
    at a converged equilibrium (up to the solver tolerance), exact for LQ games. Higher
    derivatives (gradients of gradients) are not supported.
    """
    settings = settings or SolverSettings()
    adjoint = adjoint or AdjointSettings()
    with torch.no_grad():
        sol = solve_game(_detached_game(game), x0.detach(), settings, warm_start)
    x0g = game.check_state(x0)
    b, T1, n = sol.states.shape
    T, M = T1 - 1, sol.controls.shape[-1]
    # z = (x_bar, u_bar) flattened per game, a leaf at the equilibrium.
    z0 = torch.cat([sol.states.flatten(1), sol.controls.flatten(1)], 1).requires_grad_(True)
    x = z0[:, : T1 * n].view(b, T1, n)
    u = z0[:, T1 * n :].view(b, T, M)
    with torch.enable_grad():
        xF, uF, shift = ilq_map(game, x0g, x, u, settings)
        zF = torch.cat([xF.flatten(1), uF.flatten(1)], 1)
        out = zF.clone()
        out.register_hook(_AdjointHook(zF, z0, adjoint))
    states, controls = out[:, : T1 * n].view(b, T1, n), out[:, T1 * n :].view(b, T, M)
    fields: dict[str, Any] = {f.name: getattr(sol, f.name) for f in dataclasses.fields(sol)}
    fields["states"], fields["controls"] = states, controls
    costs = total_costs(game, states, controls)
    fields["costs"] = torch.where(sol.failed[:, None], sol.costs, costs)
    if adjoint.policies:
        lq, _ = differentiable_expansion(game, states, controls, settings)
        lsol = solve_regularized(lq, settings, mu=shift).solution
        P = lsol.P
        fields["gains"] = P
        offsets = -(controls + (P @ states[:, :-1].unsqueeze(-1)).squeeze(-1))
        fields["offsets"] = torch.where(sol.failed[:, None, None], sol.offsets, offsets)
        fields["covariances"] = ece_covariance(lsol.own_hessian, settings.temperature)
        fields["value_matrices"], fields["value_vectors"] = lsol.Z[:, 0], lsol.zeta[:, 0]
    return GameSolution(**fields)
