"""The compiled backward pass of :func:`madg.solve.implicit.solve_game_differentiable` on
the CPU (:class:`_CompiledAdjoint`): one torch expansion at the equilibrium, the LQ
recursion recorded once by the compiled LQ pass, then per vector-Jacobian product the
rollout's adjoint and the LQ recursion's in compiled kernels
(:mod:`madg.solve.kernels.lq_adjoint`) and one autograd pass through the expansion only
(the mathematics: docs/solver.md, "Differentiating the equilibrium")."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.compiled_lq import Recording, record_lq
from madg.solve.differentiable import (
    _dynamics_jacobians,
    differentiable_expansion,
)
from madg.solve.ilq import GameSolution, SolverSettings
from madg.solve.kernels.lq_adjoint import LQAdjoint, rollout_adjoint
from madg.solve.krylov import AdjointStats, solve_adjoint, solve_adjoint_with_payload
from madg.solve.lq import LQGame
from madg.solve.shift import grow_shift

if TYPE_CHECKING:
    from madg.solve.implicit import AdjointSettings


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
        self.adjoint_lq: LQAdjoint | None = None  # the prepared LQ adjoint

    def _setup(self) -> None:
        b, T, n, M = self.shape
        z0 = self.z0
        with torch.enable_grad():  # (backward passes run with grad mode off)
            x = z0[:, : (T + 1) * n].view(b, T + 1, n)
            u = z0[:, (T + 1) * n :].view(b, T, M)
            lq, bad = differentiable_expansion(self._rows_game(), x, u, self.settings)
        self.lq, self.bad = lq, bad
        self.moving, self.wanted = _moving(self.game, lq, x.detach(), u.detach(),
                                           self.settings)
        plain = {k: getattr(lq, k).detach().to(torch.float64) for k in _LQ_FIELDS}
        base = LQGame.trusted(control_dims=lq.control_dims, **plain)
        s = self.settings
        mu = torch.full((b,), s.state_regularization, dtype=torch.float64)
        last: dict[str, Recording] = {}  # only the last pass is kept (each holds every
        # step's values)

        def probe(m: Tensor) -> Tensor:  # the solver's shift rule, on recorded passes
            rec = record_lq(base, m)
            if rec is None:
                raise RuntimeError("the compiled LQ pass did not serve the adjoint's LQ game")
            last["rec"] = rec
            return rec.ok

        grow_shift(mu, probe(mu), probe, s.max_regularization_increases)
        rec = last["rec"]
        X, ok = rec.sol, rec.ok
        self.C_np, self.X, self.V_all = rec.C, X, rec.V_all
        self.A_np, self.B_np = plain["A"].contiguous().numpy(), plain["B"].contiguous().numpy()
        self.owner = np.repeat(np.arange(len(lq.control_dims)), lq.control_dims).astype(np.int64)
        ok = ok.clone()
        self.P_np = np.ascontiguousarray(X[..., :n])
        self.P = torch.from_numpy(self.P_np).to(self.dtype)
        self.A, self.B = plain["A"].to(self.dtype), plain["B"].to(self.dtype)
        # games whose LQ approximation failed get no gradient (as the solver flags them)
        self.dead = ~ok | bad

    def _rows_game(self) -> Game:
        """The game whose broadcast private parameters that require gradients (one row for
        every game, in no cost or dynamics) are expanded to a row per game, views in the
        graph; sets :attr:`row_thetas`, the tensors the products differentiate: a
        product's pull-back to them is then one row per game (what GMRES's payload needs,
        :meth:`backward`), summed back to the shared row at the end."""
        b = self.shape[0]
        shared = {id(t) for a in self.game.agents for m in (a.cost, a.dynamics)
                  for t in _tensors(m)}
        wanted = {id(th) for th in self.thetas} - shared
        rows: dict[int, Tensor] = {}
        params = []
        for p in self.game.params:
            q = {}
            for k, v in p.items():
                if id(v) in wanted and v.ndim >= 1 and v.shape[0] == 1 and b > 1:
                    if id(v) not in rows:
                        rows[id(v)] = v.expand(b, *v.shape[1:])
                    q[k] = rows[id(v)]
                else:
                    q[k] = v
            params.append(q)
        self.row_thetas = [rows.get(id(th), th) for th in self.thetas]
        own = {id(v) for p in self.game.params for v in p.values()} - shared
        self.separable = all(th is self.x0 or (id(th) in own and row.ndim >= 1
                                               and row.shape[0] == b)
                             for th, row in zip(self.thetas, self.row_thetas, strict=True))
        return self.game.with_params(params)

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
        if self.adjoint_lq is None:  # what no seed changes, once per backward pass
            self.adjoint_lq = LQAdjoint(self.A_np, self.B_np, self.C_np, self.owner,
                                        self.V_all, self.X, self.moving, self.wanted)
        adj = self.adjoint_lq(dsol)
        seeds = {k: torch.from_numpy(v).to(self.dtype) for k, v in adj.items()}
        lq = self.lq
        outs, grads = [], []
        for k in _LQ_FIELDS:
            v = getattr(lq, k)
            if v is not None and v.requires_grad:
                outs.append(v)
                grads.append(seeds[k])
        thetas = self.row_thetas if need_theta else []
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
        for j, th in enumerate(self.row_thetas):
            if th is self.x0:
                lam0, prev = lam_all[:, 0], dth[j]
                dth[j] = lam0 if prev is None else prev + lam0
        dyn = [j for j, th in enumerate(self.row_thetas) if th is not self.x0
               and any(th is q for a in self.game.agents for q in _tensors(a.dynamics))]
        if dyn:
            lam_next = lam_all[:, 1:]  # lambda_{t+1}, (b, T, n)
            with torch.enable_grad():
                xs = self.z_states[:, :T].reshape(b * T, n)
                us = self.z_controls.reshape(b * T, M)
                nxt = self.game.step(xs, us)
                gd = torch.autograd.grad(nxt, [self.row_thetas[j] for j in dyn],
                                         lam_next.reshape(b * T, n), allow_unused=True)
            for j, gj in zip(dyn, gd, strict=True):
                prev = dth[j]
                if gj is not None:
                    dth[j] = gj if prev is None else prev + gj
        return dz, dth

    def _per_game(self) -> bool:
        """Whether row b of every row theta reaches game b only (x0, and private
        parameters with a row per game or expanded to one, not shared with a cost or
        dynamics): then a pull-back to them is row-wise in the seeds, as GMRES's payload
        must be (found with :attr:`row_thetas`, :meth:`_rows_game`)."""
        return self.separable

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
            return self._to_thetas(self.vjp(gx, gu, need_z=False)[1])
        # the first product gives both J'g and g'dF/dtheta (w = g + delta)
        first, total = self.vjp(gx, gu, need_z=True)
        assert first is not None
        if self.adjoint.method == "gmres" and self._per_game():
            # every theta is one game's own: each product's pull-back to theta is kept,
            # and delta's is their combination (no product of delta itself)

            def product(v: Tensor) -> tuple[Tensor, list[Tensor]]:
                dz, dth = self.vjp(*parts(v), need_z=True)
                assert dz is not None
                return dz, [torch.zeros_like(th) if d is None else d
                            for d, th in zip(dth, self.row_thetas, strict=True)]

            _, stats, pays = solve_adjoint_with_payload(first, g, product, self.adjoint)
            if pays:
                total = [p if t is None else t + p for t, p in zip(total, pays, strict=True)]
            if self.stats is not None:
                self.stats.append(stats)
            return self._to_thetas(total)
        delta, stats = solve_adjoint(first, g, jvp, self.adjoint)
        if bool((delta != 0).any()):
            _, rest = self.vjp(*parts(delta), need_z=False)
            stats = dataclasses.replace(stats, products=stats.products + 1)
            total = [r if t is None else t if r is None else t + r
                     for t, r in zip(total, rest, strict=True)]
        if self.stats is not None:
            self.stats.append(stats)
        return self._to_thetas(total)

    def _to_thetas(self, grads: list[Tensor | None]) -> list[Tensor | None]:
        """Pull-backs to :attr:`row_thetas` summed to the thetas' own shapes (a broadcast
        parameter's rows, an x0 of one row for many games)."""
        return [g if g is None or g.shape == th.shape else g.sum(0, keepdim=True)
                for g, th in zip(grads, self.thetas, strict=True)]


MASKED_COSTS_FROM = 64
"""Games from which the cost blocks' masks are found (one more expansion, at a moved
nominal of 16 games, ~9 ms): below, every entry of a block in the graph is written (the
writes the masks save are then a few hundred microseconds)."""


def _moving(game: Game, lq: LQGame, x: Tensor, u: Tensor, settings: SolverSettings
            ) -> tuple[tuple[np.ndarray, np.ndarray], dict[str, np.ndarray]]:
    """Masks of the LQ coefficients' entries whose adjoint the pull-back needs: those in
    the graph and nonzero in some game and step, at the nominal or at a randomly moved
    one of the first 16 games (an entry zero at both is zero as a function, almost
    surely: a Jacobian entry such as -v sin(heading) vanishes at heading 0 but not
    nearby; a proximity Hessian is zero while the agents are apart, and so is its
    derivative). Returns ((n, n), (n, M)) for A and B, and by cost field (Q (N, n, n),
    l (N, n), R, H, r, Q_T, l_T) those of the cost blocks (below
    :data:`MASKED_COSTS_FROM` games: all of a block in the graph)."""
    b = x.shape[0]
    costs = b >= MASKED_COSTS_FROM
    with torch.no_grad():  # a few games' moved nominals (the models are the same for all)
        s = min(b, 16)
        gen = torch.Generator(device=x.device).manual_seed(0)
        dx = 0.1 * torch.randn(x[:s].shape, generator=gen, dtype=x.dtype, device=x.device)
        du = 0.1 * torch.randn(u[:s].shape, generator=gen, dtype=u.dtype, device=u.device)
        if costs:
            moved, _ = differentiable_expansion(game.select(torch.arange(s, device=x.device)),
                                                x[:s] + dx, u[:s] + du, settings)
            moved_fields = {k: getattr(moved, k) for k in _LQ_FIELDS}
        else:
            A2, B2 = _dynamics_jacobians(game, x[:s, :-1] + dx[:, :-1], u[:s] + du)
            moved_fields = {"A": A2, "B": B2}
    out: dict[str, np.ndarray] = {}
    for k in _LQ_FIELDS:
        v = getattr(lq, k)
        lead = 1 if k in ("Q_T", "l_T") else 2  # the games' (and steps') axes
        shape = tuple(v.shape[lead:])
        if not v.requires_grad:
            out[k] = np.zeros(shape, dtype=np.bool_)
        elif k not in moved_fields:
            out[k] = np.ones(shape, dtype=np.bool_)
        else:
            out[k] = ((v.detach() != 0).flatten(0, lead - 1).any(0)
                      | (moved_fields[k].detach() != 0).flatten(0, lead - 1).any(0)).numpy()
    return (out.pop("A"), out.pop("B")), out

