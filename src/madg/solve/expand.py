"""Linearize dynamics and quadratize costs along a trajectory: the LQ game of one
iteration (:func:`expand_game`), and its regularized solution and residual
(:func:`expand_and_solve`, the solver's separate-kernel path).

Built-in models and feature costs are differentiated in closed form (in the compiled
kernels where they serve, :mod:`madg.solve.kernels`); any other dynamics or cost by
torch autodiff (:mod:`madg.solve.derivatives`), built-in feature costs per feature on
each feature's own inputs (:mod:`madg.solve.structured`). The control gradient and the
state-control cross terms are kept (the prior work dropped them, so its fixed point
was not a stationary point of each agent's cost). The torch path is differentiable.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve import kernels
from madg.solve.derivatives import batched_gradient_hessian, batched_jacobian
from madg.solve.lq import LQGame, LQSolution
from madg.solve.regularize import project_psd, solve_regularized
from madg.solve.structured import ExpansionTarget, is_structured, structured_expansion

if TYPE_CHECKING:
    from madg.solve.solution import SolverSettings


def flat_params(
    game: Game, i: int, b: int, steps: int, offset: int = 0, time_major: bool = False
) -> dict[str, Tensor]:
    """Agent i's parameters for ``steps`` consecutive steps, flattened to (b * steps, ...)
    (sample s = b' * steps + t, or with ``time_major`` s = t * b + b')."""
    out = {}
    for k, v in game.params[i].items():
        if k in game.time_varying:
            v = v[:, offset : offset + steps]
            v = v.expand(b, *v.shape[1:])
        else:
            v = v.unsqueeze(1).expand(b, steps, *v.shape[1:])
        if time_major:
            v = v.transpose(0, 1)
        out[k] = v.reshape(b * steps, *v.shape[2:])
    return out


def time_major_samples(v: Tensor) -> Tensor:
    """(B, T, ...) -> (T * B, ...) with sample s = t * B + b."""
    return v.transpose(0, 1).reshape(v.shape[0] * v.shape[1], *v.shape[2:])


def agent_jacobians(dyn: Any, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """df/dx (S, n_i, n_i) and df/du (S, n_i, m_i): closed form where the model provides
    ``jacobians``, else autograd."""
    jac = getattr(dyn, "jacobians", None)
    if jac is not None:
        return jac(x, u)
    ni = x.shape[-1]

    def f(w: Tensor) -> Tensor:
        return dyn(w[:, :ni], w[:, ni:])

    _, J = batched_jacobian(f, torch.cat([x, u], dim=-1))
    return J[:, :, :ni], J[:, :, ni:]


def linearize_dynamics(game: Game, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """A (B, T, n, n) and B (B, T, n, M) of the joint dynamics at states x (B, T, n)
    and controls u (B, T, M); agents' dynamics are independent, so A and B are
    block-structured (agents sharing one model are differentiated in one call).

    The results are views of time-major storage (T, B, ...), the layout the LQ solver's
    backward pass reads step by step."""
    b, T, n = x.shape
    M = u.shape[-1]
    S = b * T
    A = x.new_zeros(T, b, n, n)
    Bm = x.new_zeros(T, b, n, M)
    xf, uf = time_major_samples(x), time_major_samples(u)
    Af, Bf = A.view(S, n, n), Bm.view(S, n, M)
    shared = game.shared_dynamics
    if shared is not None:
        N, ni = game.num_agents, game.state_dims[0]
        Ja, Jb = agent_jacobians(shared, xf.reshape(S * N, ni), uf.reshape(S * N, -1))
        Ja, Jb = Ja.reshape(S, N, ni, ni), Jb.reshape(S, N, ni, -1)
        for i, (xs, us) in enumerate(zip(game.state_slices, game.control_slices, strict=True)):
            Af[:, xs, xs] = Ja[:, i]
            Bf[:, xs, us] = Jb[:, i]
    else:
        for agent, xs, us in zip(
            game.agents, game.state_slices, game.control_slices, strict=True
        ):
            Ja, Jb = agent_jacobians(agent.dynamics, xf[:, xs], uf[:, us])
            Af[:, xs, xs] = Ja
            Bf[:, xs, us] = Jb
    return A.transpose(0, 1), Bm.transpose(0, 1)


def stage_storage(x: Tensor, T: int, N: int, D: int) -> Tensor:
    """Zeroed homogeneous stage matrices C~ (B, T, N, D, D) as a view of storage laid out
    (T, N, D, D, B), games innermost: each block a feature writes is contiguous runs over
    the games (a batch-first layout makes each write a strided walk over the whole
    tensor), and each step is one contiguous slab that
    :func:`madg.solve.lq.solve_lq_game` reads in place."""
    return x.new_zeros(T, N, D, D, x.shape[0]).permute(4, 0, 1, 2, 3)


class StageWorkspace:
    """Stage storage reused by the successive expansions of one solve.

    The dense stage matrices are mostly structural zeros (a feature touches only its own
    coordinates), so zeroing fresh storage for every expansion (69 MB at 500 two-agent
    games) costs more than the expansion's own writes. A workspace keeps one buffer,
    all zero except the entries the last expansion wrote (its pattern), and resets only
    those before handing out the next (T, N, D, D, B) view, whatever its batch size.

    The view handed out is valid until the next :meth:`take`: an expansion made in a
    workspace must be used (solved) before the next one is made.
    """

    def __init__(self) -> None:
        self._flat: Tensor | None = None
        self._dirty: tuple[Tensor, Tensor] | None = None

    def take(self, x: Tensor, T: int, N: int, D: int) -> Tensor:
        """A zeroed (B, T, N, D, D) stage view like :func:`stage_storage`'s."""
        b = x.shape[0]
        numel = T * N * D * D * b
        flat = self._flat
        if flat is None or flat.numel() < numel or flat.dtype != x.dtype or (
            flat.device != x.device
        ):
            self._flat = flat = x.new_zeros(numel)
        elif self._dirty is not None:
            view, idx = self._dirty
            view.index_fill_(1, idx, 0.0)
        self._dirty = None
        return flat[:numel].view(T, N, D, D, b).permute(4, 0, 1, 2, 3)

    def written(self, C: Tensor, pattern: np.ndarray) -> None:
        """Record the entries (N, D, D) written into the view C (B, T, N, D, D)."""
        b, T, N, D = C.shape[0], C.shape[1], C.shape[2], C.shape[3]
        view = C.permute(1, 2, 3, 4, 0).view(T, N * D * D, b)
        idx = torch.from_numpy(np.flatnonzero(pattern)).to(C.device)
        self._dirty = (view, idx)


def quadratize_stage(
    game: Game,
    x: Tensor,
    u: Tensor,
    convexify: bool,
    workspace: StageWorkspace | None = None,
) -> tuple[Tensor, Tensor, Tensor, np.ndarray]:
    """Every agent's stage costs as homogeneous matrices C~ (B, T, N, D, D) over
    z~ = (x, 1, u) (see :func:`madg.solve.lq.homogeneous_stage`), the terminal
    Q_T (B, N, n, n), l_T (B, N, n) and the pattern (N, D, D) of the entries of C~
    written (all others are zero); details in :func:`quadratize_costs`."""
    b, T1, n = x.shape
    T = T1 - 1
    M = u.shape[-1]
    N = game.num_agents
    d = n + M
    D = d + 1
    C = stage_storage(x, T, N, D) if workspace is None else workspace.take(x, T, N, D)
    Q_T = x.new_zeros(b, N, n, n)
    l_T = x.new_zeros(b, N, n)
    compiled = kernels.expand_costs(game, x, u, convexify, C, Q_T, l_T)
    if compiled is not None:
        return C, Q_T, l_T, compiled
    pattern = np.zeros((N, d + 1, d + 1), dtype=bool)
    C_sl = C.permute(2, 3, 4, 1, 0)  # (N, D, D, T, b): coordinates first
    # Samples in time-major order s = t * b + b', matching the storage.
    z = time_major_samples(torch.cat([x[:, :T], u], dim=-1))
    t_run = torch.arange(T, device=x.device, dtype=x.dtype).repeat_interleave(b)
    xT = x[:, T]
    t_end = torch.full((b,), float(T), device=x.device, dtype=x.dtype)
    for i, agent in enumerate(game.agents):
        cost = agent.cost
        p_run = flat_params(game, i, b, T, time_major=True)
        p_end = flat_params(game, i, b, 1, offset=T)
        run = ExpansionTarget(C_sl[i], (C_sl[i, n], C_sl[i, :, n]), shift=n, mask=pattern[i])
        end = ExpansionTarget(Q_T[:, i].permute(1, 2, 0), (l_T[:, i].permute(1, 0),), shift=None)
        if is_structured(cost):
            structured_expansion(cost, z[:, :n], z[:, n:], t_run, p_run, convexify, run,
                                  (T, b))
            structured_expansion(cost, xT, None, t_end, p_end, convexify, end, (b,))
            continue

        def run_cost(w: Tensor, cost: Any = cost, p: dict[str, Tensor] = p_run) -> Tensor:
            return cost(w[:, :n], w[:, n:], t_run, p)

        def end_cost(w: Tensor, cost: Any = cost, p: dict[str, Tensor] = p_end) -> Tensor:
            return cost(w, None, t_end, p)

        quadratize = getattr(cost, "quadratize", None)
        if quadratize is not None:  # the cost's own exact expansion (e.g. a learned cost)
            g, h = quadratize(z[:, :n], z[:, n:], t_run, p_run)
            gT, hT = quadratize(xT, None, t_end, p_end)
        else:
            g, h = batched_gradient_hessian(run_cost, z)
            gT, hT = batched_gradient_hessian(end_cost, xT)
        if convexify:
            us = game.control_slices[i]
            own = slice(n + us.start, n + us.stop)
            h[:, :n, :n] = project_psd(h[:, :n, :n], 0.0)
            h[:, own, own] = project_psd(h[:, own, own], 0.0)
            hT = project_psd(hT, 0.0)
        all_z = range(d)
        run.add_grad(g.reshape(T, b, d).permute(2, 0, 1), all_z)
        run.add_hess(h.reshape(T, b, d, d).permute(2, 3, 0, 1), all_z, all_z)
        Q_T[:, i], l_T[:, i] = hT, gT
    return C, Q_T, l_T, pattern


def quadratize_costs(
    game: Game, x: Tensor, u: Tensor, convexify: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Second-order expansion of every agent's cost along (x (B, T+1, n), u (B, T, M)).

    Returns the stage Hessians C (B, T, N, d, d) and gradients c (B, T, N, d) over
    z = (x, u), d = n + M, and the terminal Q_T (B, N, n, n), l_T (B, N, n).
    With ``convexify``, Hessians are made PSD (exact gradients): structured feature
    costs per feature (:func:`structured_expansion`), any other cost by an eigenvalue
    clip of its state block and own-control block. (The solver keeps the expansion in
    homogeneous form, :func:`quadratize_stage`; this is its (x, u) reading.)
    """
    Ch, Q_T, l_T, _ = quadratize_stage(game, x, u, convexify)
    n = x.shape[-1]
    D = Ch.shape[-1]
    zi = torch.tensor([k for k in range(D) if k != n], device=x.device)
    C = Ch.index_select(-1, zi).index_select(-2, zi)
    return C, Ch[..., zi, n], Q_T, l_T


def expand_game(
    game: Game,
    x: Tensor,
    u: Tensor,
    convexify: bool = True,
    control_floor: float = 0.0,
    workspace: StageWorkspace | None = None,
) -> tuple[LQGame, Tensor]:
    """The LQ game in deviation coordinates (dx, du) around the trajectory (x, u),
    with Hessians made PSD per :func:`quadratize_costs` when ``convexify`` and
    ``control_floor`` added to the diagonal of each agent's own-control Hessian.

    Returns the LQ game and a (B,) mask of games whose expansion was not finite; those
    games are replaced by a benign placeholder (zero costs, identity control Hessians)
    so the batch stays finite, and the caller must treat them as failed. With a
    ``workspace`` the stage matrices live in its buffer (valid until its next use).
    """
    compiled = kernels.linearize(game, x)
    if compiled is None:
        A, Bm = linearize_dynamics(game, x[:, :-1], u)
        # A and B are views of time-major storage (T, B, ...): one pass finds their
        # non-finite games and their nonzero entries (which the LQ pass skips).
        scanned = kernels.scan_dynamics(A, Bm)
    else:
        A, Bm, dyn_finite, dyn_structure = compiled
        scanned = dyn_finite, dyn_structure
    C, Q_T, l_T, pattern = quadratize_stage(game, x, u, convexify, workspace)
    n, D = x.shape[-1], C.shape[-1]
    b, T, N = C.shape[0], C.shape[1], C.shape[2]
    # Every agent's control diagonal is written below (placeholder, control floor).
    ctrl = np.arange(n + 1, D)
    pattern[:, ctrl, ctrl] = True
    bad = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for p in (Q_T, l_T):
        # NaN and inf survive a sum, so one reduction per tensor finds them.
        bad |= ~torch.isfinite(p.sum(dim=tuple(range(1, p.ndim))))
    # The stage storage (T, N, D, D, B): only the written entries can be non-finite
    # (the rest are zero), so only those are checked.
    flat = C.permute(1, 2, 3, 4, 0).view(T, N * D * D, b)
    rows = np.flatnonzero(pattern)
    stage_finite = kernels.finite_stage(flat, rows)
    if stage_finite is None:
        idx = torch.from_numpy(rows).to(x.device)
        bad |= ~torch.isfinite(flat.index_select(1, idx).sum((0, 1)))
    else:
        bad |= ~stage_finite
    dyn_patterns = None
    if scanned is None:
        for p in (A, Bm):
            bad |= ~torch.isfinite(p.sum(dim=tuple(range(1, p.ndim))))
    else:
        bad |= ~scanned[0]
        dyn_patterns = scanned[1]
    if workspace is not None:
        workspace.written(C, pattern)
    any_bad = bool(bad.any())
    if any_bad:
        # Placeholder games in place (the storage layout is kept).
        for p in (A, Bm, C, Q_T, l_T):
            p[bad] = 0.0
        eye = torch.eye(D - n - 1, dtype=C.dtype, device=C.device)
        C[..., n + 1 :, n + 1 :] += bad.to(C.dtype).view(-1, 1, 1, 1, 1) * eye
    if control_floor > 0:
        for i, us in enumerate(game.control_slices):
            for k in range(n + 1 + us.start, n + 1 + us.stop):
                C[:, :, i, k, k] += control_floor
    # (Placeholder games are zeroed, so the patterns would stay valid; with any, the LQ
    # pass finds them afresh.)
    lq = LQGame.from_stage(A, Bm, C, Q_T, l_T, game.control_dims, pattern,
                           None if any_bad else dyn_patterns)
    return lq, bad


def expand_and_solve(
    game: Game,
    x: Tensor,
    u: Tensor,
    mu: Tensor,
    settings: SolverSettings,
    workspace: StageWorkspace | None = None,
) -> tuple[LQSolution, Tensor, Tensor]:
    """LQ expansion at (x, u), its solution, the residual (B,) (inf where the rollout
    diverged or the game stayed ill-posed) and the regularization shifts used (the
    expansion lives in ``workspace`` until the next call)."""
    bad = ~torch.isfinite(x).flatten(1).all(1)
    bad |= x.abs().flatten(1).amax(1) > settings.divergence_threshold
    bad |= ~torch.isfinite(u).flatten(1).all(1)
    if bad.any():
        # Keep the arithmetic finite; these games are rejected below.
        x = torch.where(bad[:, None, None], torch.zeros_like(x), x)
        u = torch.where(bad[:, None, None], torch.zeros_like(u), u)
    lq, nonfinite = expand_game(
        game, x, u, settings.convexify, settings.control_regularization, workspace
    )
    bad |= nonfinite
    sol, mu = solve_regularized(lq, mu, settings.temperature,
                                settings.max_regularization_increases)
    bad |= ~sol.ok
    residual = sol.control_gradient.abs().flatten(1).amax(1)
    residual = torch.where(bad, torch.full_like(residual, float("inf")), residual)
    return sol, residual, mu


def l2_merit(sol: LQSolution, residual: Tensor) -> Tensor:
    """The l2 merit sqrt(sum_t ||y_t||^2) of LQ solutions, inf where ``residual`` is."""
    l2 = sol.control_gradient.square().flatten(1).sum(1).sqrt()
    return torch.where(torch.isinf(residual), residual, l2)
