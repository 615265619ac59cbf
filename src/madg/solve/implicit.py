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
(I - dF/dz)' w = g (deep equilibrium models, Bai, Kolter & Koltun 2019): by default a
batched GMRES solve per game (:mod:`madg.solve.krylov`, one batched vector-Jacobian
product through F per iteration, each game stopping at its tolerance), or the fixed-point
(Neumann) iteration w <- g + (dF/dz)' w (``AdjointSettings.method``). For LQ games without
control regularization dF/dz = 0 and the first product settles it. The forward solve
keeps its compiled path. On the CPU the backward (:mod:`madg.solve.compiled_adjoint`)
differentiates only the expansion with autograd and reverses the LQ recursion and the
rollout in compiled kernels (:mod:`madg.solve.kernels.lq_adjoint`);
elsewhere (CUDA, kernels off, ``AdjointSettings.compiled=False``) F is evaluated in torch
and its products are autograd's, the reference the tests compare the compiled path with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from madg.errors import MadgError
from madg.game.game import Game
from madg.solve.compiled_adjoint import _CompiledAdjoint, _tensors
from madg.solve.differentiable import (
    differentiable_expansion,
    solve_regularized,
)
from madg.solve.ilq import GameSolution, SolverSettings, solve_game, total_costs
from madg.solve.kernels.runtime import kernel_available
from madg.solve.krylov import AdjointStats, solve_adjoint
from madg.solve.lq import ece_covariance

ADJOINT_METHODS = ("gmres", "fixed_point")


@dataclass(frozen=True)
class AdjointSettings:
    """How the backward pass of :func:`solve_game_differentiable` solves its adjoint
    (I - dF/dz)' w = g."""

    method: str = "gmres"
    """"gmres": a batched GMRES solve per game (:mod:`madg.solve.krylov`), stopping per
    game at the tolerance; "fixed_point": the Neumann series w <- g + (dF/dz)' w."""
    iterations: int = 30
    """Most products of the solve after the first: GMRES products, or fixed-point
    iterations (0: the one-step gradient w = g)."""
    tolerance: float | None = None
    """GMRES: stop a game when |g - (I - dF/dz)' w| <= tolerance |g| (2-norms);
    fixed point: when every game's update is below this, relative to its |g| (inf-norm).
    None (default): the solver's tolerance, at least 1e-12 (:meth:`resolved`): the
    equilibrium itself is only that close to its fixed point, and a tighter adjoint buys
    products, not accuracy (500 crossing games at solver tolerance 1e-3: the gradient
    1.301e-3 from the exact one with an adjoint of 1e-4, 7 products; 1.318e-3 with 1e-3,
    6 products)."""
    restart: int = 60
    """GMRES restarts every this many products (its basis: restart x B x dim z values)."""
    policies: bool = True
    """Also differentiate the gains, offsets, covariances and values (one more torch
    expansion and LQ solve at the equilibrium); else those fields are detached."""
    compiled: bool = True
    """On the CPU (float64 or float32, kernels on), run the LQ recursion's adjoint and the
    rollout's in compiled form (:class:`_CompiledAdjoint`); else (or on CUDA) the torch
    reference: vector-Jacobian products through the torch step F."""

    def __post_init__(self) -> None:
        if self.method not in ADJOINT_METHODS:
            raise MadgError(f"AdjointSettings.method must be one of {ADJOINT_METHODS}, "
                            f"got {self.method!r}")
        if self.iterations < 0 or self.restart < 1 or not (
                self.tolerance is None or self.tolerance >= 0):
            raise MadgError("AdjointSettings needs iterations >= 0, restart >= 1 and "
                            f"tolerance >= 0, got {self.iterations}, {self.restart}, "
                            f"{self.tolerance}")

    def resolved(self, settings: SolverSettings) -> AdjointSettings:
        """These settings with the tolerance set: the given one, or (None) the solver's
        tolerance, at least 1e-12."""
        if self.tolerance is not None:
            return self
        return dataclasses.replace(self, tolerance=max(settings.tolerance, 1e-12))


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
    """The backward hook on the equilibrium (torch reference): g -> w = (I - dF/dz)^-T g,
    with the products J'v by autograd through the torch step F."""

    def __init__(self, zF: Tensor, z0: Tensor, adjoint: AdjointSettings,
                 stats: list[AdjointStats] | None = None) -> None:
        self.zF, self.z0, self.adjoint, self.stats = zF, z0, adjoint, stats

    def __call__(self, g: Tensor) -> Tensor:
        if self.adjoint.iterations == 0:
            return g

        def jvp(v: Tensor) -> Tensor:
            (jw,) = torch.autograd.grad(self.zF, self.z0, v, retain_graph=True)
            return jw

        delta, stats = solve_adjoint(jvp(g), g, jvp, self.adjoint)
        if self.stats is not None:
            self.stats.append(stats)
        return g + delta


class _Equilibrium(torch.autograd.Function):
    """Identity on the converged (states, controls) whose backward is the adjoint."""

    @staticmethod
    def forward(ctx: Any, engine: _CompiledAdjoint, *thetas: Tensor) -> tuple[Tensor, Tensor]:
        ctx.engine = engine
        return engine.z_states.clone(), engine.z_controls.clone()

    @staticmethod
    def backward(ctx: Any, gx: Tensor, gu: Tensor) -> tuple[Tensor | None, ...]:
        grads = ctx.engine.backward(gx, gu)
        return (None, *grads)


def _thetas(game: Game, x0: Tensor) -> list[Tensor]:
    """Every tensor the solution depends on that requires gradients (x0 first)."""
    out: list[Tensor] = []
    seen: set[int] = set()
    cands = [x0, *(v for p in game.params for v in p.values()),
             *(t for a in game.agents for m in (a.cost, a.dynamics) for t in _tensors(m))]
    for t in cands:
        if isinstance(t, Tensor) and t.requires_grad and id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return out


def solve_game_differentiable(
    game: Game,
    x0: Tensor,
    settings: SolverSettings | None = None,
    warm_start: GameSolution | Tensor | None = None,
    adjoint: AdjointSettings | None = None,
    stats: list[AdjointStats] | None = None,
) -> GameSolution:
    """:func:`madg.solve.solve_game` whose result is differentiable in x0, the private
    parameters and every tensor or nn.Module parameter of the costs and dynamics.

    The forward solve runs as usual (compiled where it applies) on detached inputs; the
    states and controls are then one differentiable iLQ step F from the equilibrium, with
    a hook that turns the incoming gradient g into the adjoint w = (I - dF/dz)^-T g. Exact
    at a converged equilibrium (up to the solver tolerance), exact for LQ games. Higher
    derivatives (gradients of gradients) are not supported. Each backward pass appends
    its :class:`AdjointStats` to ``stats`` where given.
    """
    settings = settings or SolverSettings()
    adjoint = (adjoint or AdjointSettings()).resolved(settings)
    with torch.no_grad():
        sol = solve_game(_detached_game(game), x0.detach(), settings, warm_start)
    x0g = game.check_state(x0)
    if adjoint.compiled and kernel_available() and x0g.device.type == "cpu":
        thetas = _thetas(game, x0g)
        engine = _CompiledAdjoint(game, sol, x0g, thetas, settings, adjoint, stats)
        states, controls = _Equilibrium.apply(engine, *thetas)
        return _finish(game, sol, states, controls, settings, adjoint, None)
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
        out.register_hook(_AdjointHook(zF, z0, adjoint, stats))
    states, controls = out[:, : T1 * n].view(b, T1, n), out[:, T1 * n :].view(b, T, M)
    return _finish(game, sol, states, controls, settings, adjoint, shift)


def _finish(game: Game, sol: GameSolution, states: Tensor, controls: Tensor,
            settings: SolverSettings, adjoint: AdjointSettings,
            shift: Tensor | None) -> GameSolution:
    """The solution with differentiable states and controls, costs (and policies)."""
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
