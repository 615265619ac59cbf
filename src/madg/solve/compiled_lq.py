"""The LQ game's ECE solution as one autograd node on the CPU: the compiled LQ pass
forward (:func:`madg.solve.kernels.lq_pass.lq_pass`, every step's values kept) and the
compiled LQ adjoint backward (:class:`madg.solve.kernels.lq_adjoint.LQAdjoint`), in place
of autograd through :func:`madg.solve.differentiable.solve_lq_autograd`'s torch
recursion (two bmm, a batched solve and a concatenation per step, each with its own
backward).

:func:`solve_lq_compiled` gives what ``solve_lq_autograd`` gives, the gains P, offsets a,
own-control Hessians S^ii, control gradients y and the first step's values (Z, zeta),
differentiable in every field of the LQ game (A, B, Q, l, R, H, r, Q_T, l_T), in float64
whatever the game's dtype (float32 games are solved in float64 and their results and
gradients cast back). Q, R and Q_T are symmetric in every LQ game: their gradients are
the symmetric parts (what any symmetric perturbation sees). The equilibrium likelihood
of the learned game's training (:mod:`madg.learn.game_likelihood`), the policies of
:func:`madg.solve.implicit.solve_game_differentiable` and the likelihood of
:mod:`madg.solve.likelihood` take it where the kernels serve (CPU; first derivatives:
gradients of gradients go through the torch recursion).

The adjoint's seeds (docs/solver.md, "Differentiating the equilibrium"): [dP da] as the
implicit gradient's; the own-control Hessians' and the control gradients' as seeds of
the control rows of the Q^i (own = sym(S masked to each agent's block), so dS = mask *
sym(d own)); the values' as the seed of V_0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from madg.solve.kernels.lq_adjoint import LQAdjoint, cost_block_shapes
from madg.solve.kernels.lq_pass import lq_pass
from madg.solve.kernels.runtime import kernel_available
from madg.solve.lq import LQGame, LQSolution

_FIELDS = ("A", "B", "Q", "l", "R", "H", "r", "Q_T", "l_T")


def stage_games_last(g: LQGame) -> Tensor:
    """The homogeneous stage matrices of ``g`` (:func:`madg.solve.lq.homogeneous_stage`)
    laid out (T, N, D, D, b), games innermost (the compiled LQ pass's layout), written
    block by block (no concatenation, no copy)."""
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


@dataclass(frozen=True)
class Recording:
    """The compiled LQ pass of a game, as the adjoint reads it: C (T, N, D, D, b) the
    stage matrices, sol (b, T, M, n+1) [P a], V_all (T+1, b, n+1, N, n+1) every step's
    values (numpy, float64), and the pass's y (b, T, M), own (b, T, M, M) and ok (b,)."""

    C: np.ndarray
    sol: np.ndarray
    V_all: np.ndarray
    y: Tensor
    own: Tensor
    ok: Tensor


def record_lq(lq: LQGame, mu: Tensor | None = None) -> Recording | None:
    """The compiled LQ pass of ``lq`` (float64 CPU tensors, no graph) shifted by mu
    (:func:`shift_states`; None or zero: none), every step's values kept; None where the
    kernel does not serve."""
    from madg.solve.differentiable import shift_states

    g = lq if mu is None or bool((mu == 0).all()) else shift_states(lq, mu)
    A, Bm = g.A, g.B
    b, T, n, _ = A.shape
    N = g.num_agents
    Cs = stage_games_last(g)  # (T, N, D, D, b)
    C = Cs.permute(4, 0, 1, 2, 3)  # lq_pass's own permutation of it is then free
    VT = A.new_zeros(b, N, n + 1, n + 1)
    VT[..., :n, :n], VT[..., :n, n], VT[..., n, :n] = g.Q_T, g.l_T, g.l_T
    out = lq_pass(g, C, A.transpose(0, 1), Bm.transpose(0, 1), VT.transpose(1, 2).contiguous(),
                  True)
    if out is None:
        return None
    sol_t, y_t, own_t, ok, V_all = out
    return Recording(Cs.numpy(), sol_t.transpose(0, 1).contiguous().numpy(), V_all.numpy(),
                     y_t.transpose(0, 1), own_t.transpose(0, 1), ok)


def _plain(fields: dict[str, Tensor | None], control_dims: tuple[int, ...]) -> LQGame:
    kw: dict[str, Any] = {k: None if v is None else v.detach().to(torch.float64).contiguous()
                          for k, v in fields.items()}
    return LQGame.trusted(control_dims=control_dims, **kw)


class _CompiledLQ(torch.autograd.Function):
    """(A, B, Q, l, R, H, r, Q_T, l_T) -> (P, a, own, y, Z0, zeta0, ok) by the compiled
    pass, its backward the compiled adjoint (first derivatives only)."""

    @staticmethod
    def forward(ctx: Any, control_dims: tuple[int, ...], *values: Tensor | None) -> Any:
        fields = dict(zip(_FIELDS, values, strict=True))
        dtype = values[0].dtype  # type: ignore[union-attr]
        g = _plain(fields, control_dims)
        rec = record_lq(g)
        if rec is None:  # the callers check that the kernels serve
            raise RuntimeError("the compiled LQ pass did not serve the game")
        b, T, n, _ = g.A.shape
        N = len(control_dims)
        sol = torch.from_numpy(rec.sol)
        V0 = torch.from_numpy(rec.V_all[0]).permute(0, 2, 1, 3)  # (b, N, n+1, n+1)
        owner = np.repeat(np.arange(N), control_dims).astype(np.int64)
        ctx.saved = (g, rec, owner, control_dims)
        ctx.dtypes = [None if v is None else v.dtype for v in values]
        ctx.mark_non_differentiable(rec.ok)
        ctx.set_materialize_grads(False)
        # copies (not views of the recording the backward reads: a caller's in-place
        # write to an output must not change the gradient)
        cast = (lambda t: t.to(dtype)) if dtype != torch.float64 else (lambda t: t.clone())
        return (cast(sol[..., :n]), cast(sol[..., n]), cast(rec.own), cast(rec.y),
                cast(V0[:, None, :, :n, :n]), cast(V0[:, None, :, :n, n]), rec.ok)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, dP: Tensor | None, da: Tensor | None, down: Tensor | None,
                 dy: Tensor | None, dZ: Tensor | None, dzeta: Tensor | None,
                 _dok: Tensor | None) -> tuple[Tensor | None, ...]:
        g, rec, owner, control_dims = ctx.saved
        b, T, n, _ = g.A.shape
        N, M = len(control_dims), int(g.B.shape[-1])
        n1 = n + 1
        f64 = torch.float64
        dsol = torch.zeros(b, T, M, n1, dtype=f64)
        if dP is not None:
            dsol[..., :n] = dP.to(f64)
        if da is not None:
            dsol[..., n] = da.to(f64)
        seeded = down is not None or dy is not None or dZ is not None or dzeta is not None
        drows = dV0 = None
        if seeded:
            rows = torch.zeros(b, T, M, n1 + M, dtype=f64)
            if dy is not None:
                rows[..., n] = dy.to(f64)
            if down is not None:
                block = torch.from_numpy(owner[:, None] == owner[None, :])
                d = down.to(f64)
                rows[..., n1:] = torch.where(block, 0.5 * (d + d.mT), 0.0)
            V = torch.zeros(b, N, n1, n1, dtype=f64)
            if dZ is not None:
                V[..., :n, :n] = dZ[:, 0].to(f64)
            if dzeta is not None:
                V[..., :n, n] = dzeta[:, 0].to(f64)
            drows, dV0 = rows.numpy(), V.numpy()
        need = dict(zip(_FIELDS, ctx.needs_input_grad[1:], strict=True))
        wanted = {k: np.full(sh, need[k], dtype=np.bool_)
                  for k, sh in cost_block_shapes(N, n, M).items()}
        moving = (np.full((n, n), need["A"], dtype=np.bool_),
                  np.full((n, M), need["B"], dtype=np.bool_))
        adj = LQAdjoint(g.A.numpy(), g.B.numpy(), rec.C, owner, rec.V_all, rec.sol,
                        moving, wanted)(dsol.numpy(), drows, dV0)
        out: list[Tensor | None] = [None]  # control_dims
        for k, dtype in zip(_FIELDS, ctx.dtypes, strict=True):
            if not need[k] or getattr(g, k) is None:
                out.append(None)
                continue
            grad = torch.from_numpy(np.array(adj[k]))  # a copy: the views are reused
            if k in ("Q", "R", "Q_T"):  # symmetric matrices: the symmetric part
                grad = 0.5 * (grad + grad.mT)
            out.append(grad.to(dtype))
        return tuple(out)


def compiled_lq_serves(lq: LQGame) -> bool:
    """Whether :func:`solve_lq_compiled` serves ``lq``: CPU tensors, kernels on (its
    backward is first order: gradients of gradients raise)."""
    return kernel_available() and lq.A.device.type == "cpu" and lq.stage is None


def solve_lq_compiled(lq: LQGame) -> LQSolution:
    """:func:`madg.solve.differentiable.solve_lq_autograd` by the compiled pass and its
    compiled adjoint (module docstring); ``lq`` on the CPU (:func:`compiled_lq_serves`)."""
    values = [getattr(lq, k) for k in _FIELDS]
    P, a, own, y, Z, zeta, ok = _CompiledLQ.apply(tuple(lq.control_dims), *values)
    return LQSolution(P=P, a=a, Z=Z, zeta=zeta, covariance=None, ok=ok, control_gradient=y,
                      own_hessian=own)
