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
keeps its compiled path. On the CPU the backward
(:class:`_CompiledAdjoint`) differentiates only the expansion with autograd and reverses
the LQ recursion and the rollout in compiled kernels (:mod:`madg.solve.kernels.lq_adjoint`);
elsewhere (CUDA, kernels off, ``AdjointSettings.compiled=False``) F is evaluated in torch
and its products are autograd's, the reference the tests compare the compiled path with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from madg.errors import MadgError
from madg.game.game import Game
from madg.solve.differentiable import (
    _dynamics_jacobians,
    differentiable_expansion,
    shift_states,
    solve_regularized,
)
from madg.solve.ilq import GameSolution, SolverSettings, solve_game, total_costs
from madg.solve.kernels.lq_adjoint import lq_adjoint_lanes, rollout_adjoint
from madg.solve.kernels.lq_pass import lq_pass
from madg.solve.kernels.runtime import kernel_available
from madg.solve.krylov import AdjointStats, solve_adjoint
from madg.solve.lq import LQGame, ece_covariance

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
    None (default): a tenth of the solver's tolerance, at least 1e-12 (:meth:`resolved`):
    the equilibrium itself is only that close to its fixed point, and a tighter adjoint
    buys products, not accuracy."""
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
        """These settings with the tolerance set: the given one, or (None) a tenth of the
        solver's tolerance, at least 1e-12."""
        if self.tolerance is not None:
            return self
        return dataclasses.replace(self, tolerance=max(0.1 * settings.tolerance, 1e-12))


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


_LQ_FIELDS = ("A", "B", "Q", "l", "R", "H", "r", "Q_T", "l_T")


class _CompiledAdjoint:
    """The backward pass of the equilibrium with the LQ recursion and the rollout reversed
    in compiled form: one torch expansion at z* (in the graph), the LQ recursion recorded
    once (numba), then per vector-Jacobian product v -> (dF/dz)'v, v'dF/dtheta: the
    rollout's adjoint (torch, no graph; at the fixed point the rollout runs on the
    nominal, so the gains' own adjoint vanishes), the LQ adjoint (numba) and one
    autograd pass through the expansion only."""

    def __init__(self, game: Game, sol: GameSolution, x0: Tensor, thetas: list[Tensor],
                 settings: SolverSettings, adjoint: AdjointSettings,
                 stats: list[AdjointStats] | None = None) -> None:
        self.game, self.settings, self.adjoint = game, settings, adjoint
        self.stats = stats
        self.x0, self.thetas = x0, thetas
        states, controls = sol.states.detach(), sol.controls.detach()
        self.dtype = states.dtype
        b, T1, n = states.shape
        self.shape = (b, T1 - 1, n, controls.shape[-1])
        self.z0 = torch.cat([states.flatten(1), controls.flatten(1)], 1).requires_grad_(True)
        self.z_states, self.z_controls = states, controls
        self.lq: LQGame | None = None
        self.buffers: dict[str, np.ndarray] | None = None  # the LQ adjoint's outputs

    def _setup(self) -> None:
        b, T, n, M = self.shape
        z0 = self.z0
        with torch.enable_grad():  # (backward passes run with grad mode off)
            x = z0[:, : (T + 1) * n].view(b, T + 1, n)
            u = z0[:, (T + 1) * n :].view(b, T, M)
            lq, bad = differentiable_expansion(self.game, x, u, self.settings)
        self.lq, self.bad = lq, bad
        self.moving = _moving(self.game, lq, x.detach(), u.detach())
        plain = {k: getattr(lq, k).detach().to(torch.float64) for k in _LQ_FIELDS}
        base = LQGame.trusted(control_dims=lq.control_dims, **plain)
        s = self.settings
        mu = torch.full((b,), s.state_regularization, dtype=torch.float64)
        rec = _record(base, mu)
        for _ in range(s.max_regularization_increases):  # the solver's shift rule
            if rec is None or bool(rec[3].all()):
                break
            mu = torch.where(rec[3], mu, torch.clamp(mu * 10.0, min=1e-3))
            rec = _record(base, mu)
        if rec is None:
            raise RuntimeError("the compiled LQ pass did not serve the adjoint's LQ game")
        C, X, V_all, ok = rec
        self.C_np, self.X, self.V_all = C, X, V_all
        self.A_np, self.B_np = plain["A"].contiguous().numpy(), plain["B"].contiguous().numpy()
        self.owner = np.repeat(np.arange(len(lq.control_dims)), lq.control_dims).astype(np.int64)
        ok = ok.clone()
        self.P_np = np.ascontiguousarray(X[..., :n])
        self.P = torch.from_numpy(self.P_np).to(self.dtype)
        self.A, self.B = plain["A"].to(self.dtype), plain["B"].to(self.dtype)
        # games whose LQ approximation failed get no gradient (as the solver flags them)
        self.dead = ~ok | bad

    def vjp(
        self, vx: Tensor, vu: Tensor, need_z: bool, need_theta: bool = True
    ) -> tuple[Tensor | None, list[Tensor | None]]:
        """(dF/dz)'v (B, dim z) (when ``need_z``) and v'dF/dtheta for v = (vx, vu) (when
        ``need_theta``, else a list of None)."""
        if self.lq is None:
            self._setup()
        assert self.lq is not None
        b, T, n, M = self.shape
        live = (~self.dead).to(vx.dtype)
        vx, vu = vx * live[:, None, None], vu * live[:, None, None]
        lam_np, nu_np = rollout_adjoint(self.A_np, self.B_np, self.P_np,
                                        vx.to(torch.float64).contiguous().numpy(),
                                        vu.to(torch.float64).contiguous().numpy())
        lam_all = torch.from_numpy(lam_np).to(self.dtype)  # (b, T+1, n)
        nu_all = torch.from_numpy(nu_np).to(self.dtype)  # (b, T, M): d u_bar; da = -nu
        dsol = np.zeros(self.X.shape)
        dsol[..., n] = -nu_np
        adj = lq_adjoint_lanes(self.A_np, self.B_np, self.C_np, self.owner, self.V_all,
                               self.X, dsol, self.moving, out=self.buffers)
        self.buffers = adj
        seeds = {k: torch.from_numpy(v).to(self.dtype) for k, v in adj.items()}
        lq = self.lq
        outs, grads = [], []
        for k in _LQ_FIELDS:
            v = getattr(lq, k)
            if v is not None and v.requires_grad:
                outs.append(v)
                grads.append(seeds[k])
        thetas = self.thetas if need_theta else []
        inputs = ([self.z0] if need_z else []) + thetas
        got: list[Tensor | None] = [None] * len(inputs)
        if outs:
            got = list(torch.autograd.grad(outs, inputs, grads, retain_graph=True,
                                           allow_unused=True))
        dz = None
        if need_z:
            dz = got.pop(0)
            # u_t = u_bar_t - P_t (x_t - x_bar_t) - a_t: d x_bar_t = P_t' nu_t
            dxb = torch.nn.functional.pad((self.P.mT @ nu_all.unsqueeze(-1)).squeeze(-1),
                                          (0, 0, 0, 1))
            roll = torch.cat([dxb.flatten(1), nu_all.flatten(1)], 1)
            dz = roll if dz is None else dz + roll
        if not need_theta:
            return dz, [None] * len(self.thetas)
        # theta's pull-back through the rollout: x0, and the dynamics' own tensors
        dth = got
        for j, th in enumerate(self.thetas):
            if th is self.x0:
                lam0, prev = lam_all[:, 0], dth[j]
                dth[j] = lam0 if prev is None else prev + lam0
        dyn = [j for j, th in enumerate(self.thetas) if th is not self.x0
               and any(th is q for a in self.game.agents for q in _tensors(a.dynamics))]
        if dyn:
            lam_next = lam_all[:, 1:]  # lambda_{t+1}, (b, T, n)
            with torch.enable_grad():
                xs = self.z_states[:, :T].reshape(b * T, n)
                us = self.z_controls.reshape(b * T, M)
                nxt = self.game.step(xs, us)
                gd = torch.autograd.grad(nxt, [self.thetas[j] for j in dyn],
                                         lam_next.reshape(b * T, n), allow_unused=True)
            for j, gj in zip(dyn, gd, strict=True):
                prev = dth[j]
                if gj is not None:
                    dth[j] = gj if prev is None else prev + gj
        return dz, dth

    def backward(self, gx: Tensor, gu: Tensor) -> list[Tensor | None]:
        b, T, n, M = self.shape
        split = (T + 1) * n

        def parts(v: Tensor) -> tuple[Tensor, Tensor]:
            return v[:, :split].view(b, T + 1, n), v[:, split:].view(b, T, M)

        def jvp(v: Tensor) -> Tensor:
            dz, _ = self.vjp(*parts(v), need_z=True, need_theta=False)
            assert dz is not None
            return dz

        g = torch.cat([gx.flatten(1), gu.flatten(1)], 1)
        if self.adjoint.iterations == 0:  # the one-step gradient
            return self.vjp(gx, gu, need_z=False)[1]
        # the first product gives both J'g and g'dF/dtheta (w = g + delta)
        first, total = self.vjp(gx, gu, need_z=True)
        assert first is not None
        delta, stats = solve_adjoint(first, g, jvp, self.adjoint)
        if bool((delta != 0).any()):
            _, rest = self.vjp(*parts(delta), need_z=False)
            stats = dataclasses.replace(stats, products=stats.products + 1)
            total = [r if t is None else t if r is None else t + r
                     for t, r in zip(total, rest, strict=True)]
        if self.stats is not None:
            self.stats.append(stats)
        return total


def _moving(game: Game, lq: LQGame, x: Tensor, u: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Masks (n, n), (n, M) of the entries of A and B whose adjoint the pull-back needs:
    those in the graph and nonzero in some game and step, at the nominal or at a randomly
    moved one of the first 16 games (an entry zero at both is zero as a function, almost
    surely: a Jacobian entry such as -v sin(heading) vanishes at heading 0 but not
    nearby)."""
    b, T1, n = x.shape
    M = u.shape[-1]
    masks = []
    with torch.no_grad():  # a few games' moved nominals (the models are the same for all)
        s = min(b, 16)
        gen = torch.Generator(device=x.device).manual_seed(0)
        dx = 0.1 * torch.randn(x[:s, :-1].shape, generator=gen, dtype=x.dtype, device=x.device)
        du = 0.1 * torch.randn(u[:s].shape, generator=gen, dtype=u.dtype, device=u.device)
        A2, B2 = _dynamics_jacobians(game, x[:s, :-1] + dx, u[:s] + du)
    for v, v2, shape in ((lq.A, A2, (n, n)), (lq.B, B2, (n, M))):
        if not v.requires_grad:
            masks.append(np.zeros(shape, dtype=np.bool_))
            continue
        nz = (v.detach() != 0).flatten(0, 1).any(0) | (v2.detach() != 0).flatten(0, 1).any(0)
        masks.append(nz.numpy())
    return masks[0], masks[1]


def _stage_games_last(g: LQGame) -> Tensor:
    """:func:`homogeneous_stage` of ``g`` laid out (T, N, D, D, b), games innermost (the
    compiled LQ pass's layout), written block by block (no concatenation, no copy)."""
    b, T, N, n, _ = g.Q.shape
    M = g.R.shape[-1]
    n1 = n + 1
    Cs = g.Q.new_empty(T, N, n1 + M, n1 + M, b)
    Cs[:, :, n, n, :] = 0.0
    if g.H is None:
        Cs[:, :, n1:, :n, :] = 0.0
        Cs[:, :, :n, n1:, :] = 0.0
    if g.r is None:
        Cs[:, :, n1:, n, :] = 0.0
        Cs[:, :, n, n1:, :] = 0.0

    def put(rows: slice, cols: slice, v: Tensor) -> None:
        Cs[:, :, rows, cols, :] = v.permute(1, 2, 3, 4, 0)

    x, one, u = slice(0, n), slice(n, n1), slice(n1, n1 + M)
    put(x, x, g.Q)
    put(x, one, g.l.unsqueeze(-1))
    put(one, x, g.l.unsqueeze(-2))
    put(u, u, g.R)
    if g.H is not None:
        put(u, x, g.H)
        put(x, u, g.H.mT)
    if g.r is not None:
        put(u, one, g.r.unsqueeze(-1))
        put(one, u, g.r.unsqueeze(-2))
    return Cs


def _record(lq: LQGame, mu: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray, Tensor] | None:
    """The compiled LQ pass of ``lq`` shifted by mu (:func:`shift_states`), every step's
    values kept: (C (T, N, D, D, b), [P a] (b, T, M, n+1), V_all (T+1, b, n+1, N, n+1),
    ok (b,)) as the adjoint kernel reads them; None where the kernel does not serve."""
    g = lq if bool((mu == 0).all()) else shift_states(lq, mu)
    A, Bm = g.A, g.B
    b, T, n, _ = A.shape
    N = g.num_agents
    Cs = _stage_games_last(g)  # (T, N, D, D, b)
    C = Cs.permute(4, 0, 1, 2, 3)  # lq_pass's own permutation of it is then free
    VT = A.new_zeros(b, N, n + 1, n + 1)
    VT[..., :n, :n], VT[..., :n, n], VT[..., n, :n] = g.Q_T, g.l_T, g.l_T
    out = lq_pass(g, C, A.transpose(0, 1), Bm.transpose(0, 1), VT.transpose(1, 2).contiguous(),
                  True)
    if out is None:
        return None
    sol_t, _, _, ok, V_all = out
    return Cs.numpy(), sol_t.transpose(0, 1).contiguous().numpy(), V_all.numpy(), ok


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
