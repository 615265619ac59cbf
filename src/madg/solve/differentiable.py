"""The LQ approximation of a game as a differentiable function of the trajectory and of
every parameter (private parameter tensors, tensors inside costs and dynamics, the
parameters of ``torch.nn.Module`` costs and dynamics).

The forward solver's expansion is built for speed: its autodiff derivatives of learned
costs are detached, and float64 CPU tensors outside autograd take compiled kernels. The
equilibrium likelihood and the implicit gradient of :func:`madg.solve.solve_game` need the
same LQ game as a function autograd can differentiate, so this module

* expands feature costs whose every feature has closed-form derivatives (all of
  :mod:`madg.game.costs`) per feature in closed form, as the solver does, with the
  solver's per-feature PSD projection (the local block only where a local feature is not
  convex or has a negative weight; each pair's 2x2 Hessian in closed form), written out
  of place: the solver's in-place writes into its stage storage would cost a copy of
  that storage per write in the backward pass;
* expands every other cost (a network, a :class:`madg.game.QuadraticCost`, a feature
  without closed-form derivatives) and every dynamics model without closed-form
  ``jacobians`` by reverse-over-reverse autodiff with ``create_graph=True``, with the
  forward solver's projection of such costs (an eigenvalue clip of the state block and
  of the own-control block, only where a block is indefinite) and the same control floor.

A feature cost with a feature lacking closed-form derivatives is therefore projected as a
whole (state block, own-control block) rather than per feature; for convex costs the two
agree. Gradients through a projection are those of the projected (regularised) objective.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.compiled_lq import compiled_lq_serves, solve_lq_compiled
from madg.solve.ilq import SolverSettings
from madg.solve.lq import LQGame, LQSolution, homogeneous_stage, solve_lq_game
from madg.solve.regularize import PSDClip, project_psd2
from madg.solve.scatter import scatter_columns
from madg.solve.shift import grow_shift


def _closed_form_cost(cost: object) -> bool:
    """A feature cost whose every feature the solver differentiates in closed form."""
    from madg.game.costs import FeatureCost

    if not isinstance(cost, FeatureCost):
        return False
    return all(
        (hasattr(f, "inputs") and hasattr(f, "derivatives"))
        or (hasattr(f, "pair") and hasattr(f, "others") and hasattr(f, "pair_derivatives"))
        for f in cost.features
    )


def _flat(game: Game, i: int, b: int, steps: int, offset: int = 0) -> dict[str, Tensor]:
    """Agent i's parameters for ``steps`` steps from ``offset`` as (b * steps, ...),
    sample s = b' * steps + t (batch-major)."""
    out = {}
    for k, v in game.params[i].items():
        if k in game.time_varying:
            v = v[:, offset : offset + steps]
        else:
            v = v.unsqueeze(1).expand(v.shape[0], steps, *v.shape[1:])
        v = v.expand(b, *v.shape[1:])
        out[k] = v.reshape(b * steps, *v.shape[2:])
    return out


def _grad_hess(f: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor]:
    """Gradient (S, d) and symmetric Hessian (S, d, d) of a sample-wise scalar map, kept
    in the autograd graph (samples independent: one reverse pass per coordinate)."""
    with torch.enable_grad():
        zz = z if z.requires_grad else z.detach().requires_grad_(True)
        val = f(zz)
        (g,) = torch.autograd.grad(val.sum(), zz, create_graph=True)
        cols = []
        for c in range(z.shape[-1]):
            if not g.requires_grad:
                cols.append(torch.zeros_like(z))
                continue
            (col,) = torch.autograd.grad(
                g[:, c].sum(), zz, create_graph=True, retain_graph=True, allow_unused=True
            )
            cols.append(torch.zeros_like(z) if col is None else col)
    h = torch.stack(cols, dim=-1)
    return g, 0.5 * (h + h.transpose(-1, -2))


def _jacobian(f: Callable[[Tensor], Tensor], z: Tensor) -> Tensor:
    """Jacobian (S, k, d) of a sample-wise map (S, d) -> (S, k), kept in the graph."""
    with torch.enable_grad():
        zz = z if z.requires_grad else z.detach().requires_grad_(True)
        val = f(zz)
        rows = []
        for j in range(val.shape[-1]):
            (r,) = torch.autograd.grad(
                val[:, j].sum(), zz, create_graph=True, retain_graph=True, allow_unused=True
            )
            rows.append(torch.zeros_like(z) if r is None else r)
    return torch.stack(rows, dim=1)


def project_psd(h: Tensor) -> Tensor:
    """Eigenvalue clip of symmetric matrices (..., d, d) at 0 where they are indefinite
    (the forward solver's test: a Cholesky shifted by 1e-9 (1 + max |diag|) fails), left
    untouched elsewhere; differentiable where it clips (:class:`PSDClip`)."""
    d = h.shape[-1]
    flat = h.reshape(-1, d, d)
    eye = torch.eye(d, dtype=h.dtype, device=h.device)
    with torch.no_grad():
        tol = 1e-9 * (1.0 + flat.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
        _, info = torch.linalg.cholesky_ex(flat + tol[:, None, None] * eye)
        bad = torch.nonzero(info != 0).flatten()
    if bad.numel() == 0:
        return h
    fixed = PSDClip.apply(flat.index_select(0, bad))  # a gradient finite where eigh's is not
    return flat.index_copy(0, bad, fixed).reshape(h.shape)


def _dynamics_jacobians(game: Game, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """A (B, T, n, n), B (B, T, n, M) of the joint dynamics at x (B, T, n), u (B, T, M):
    closed form where a model provides ``jacobians``, else autodiff kept in the graph."""
    b, T, n = x.shape
    M = u.shape[-1]
    rows_a, rows_b = [], []
    for agent, xs, us in zip(game.agents, game.state_slices, game.control_slices, strict=True):
        dyn: Any = agent.dynamics
        xi, ui = x[..., xs].reshape(b * T, -1), u[..., us].reshape(b * T, -1)
        ni = xi.shape[-1]
        jac = getattr(dyn, "jacobians", None)
        if jac is not None:
            Ja, Jb = jac(xi, ui)
        else:

            def f(w: Tensor, dyn: Any = dyn, ni: int = ni) -> Tensor:
                return dyn(w[:, :ni], w[:, ni:])

            J = _jacobian(f, torch.cat([xi, ui], dim=-1))
            Ja, Jb = J[..., :ni], J[..., ni:]
        Ja, Jb = Ja.reshape(b, T, ni, ni), Jb.reshape(b, T, ni, -1)
        rows_a.append(torch.nn.functional.pad(Ja, (xs.start, n - xs.stop)))
        rows_b.append(torch.nn.functional.pad(Jb, (us.start, M - us.stop)))
    return torch.cat(rows_a, dim=-2), torch.cat(rows_b, dim=-2)


def _generic_cost_blocks(
    game: Game, i: int, x: Tensor, u: Tensor, convexify: bool, control_floor: float
) -> dict[str, Tensor]:
    """Agent i's stage and terminal expansion (Q, l, R, H, r per step; Q_T, l_T) of a cost
    the solver differentiates by autodiff, in the graph, projected as the solver does."""
    b, T1, n = x.shape
    T = T1 - 1
    M = u.shape[-1]
    cost: Any = game.agents[i].cost
    xf = x[:, :T].reshape(b * T, n)
    z = torch.cat([xf, u.reshape(b * T, M)], dim=-1)
    t_run = torch.arange(T, device=x.device, dtype=x.dtype).repeat(b)
    t_end = torch.full((b,), float(T), device=x.device, dtype=x.dtype)
    p_run, p_end = _flat(game, i, b, T), _flat(game, i, b, 1, offset=T)
    g, h = _grad_hess(lambda w: cost(w[:, :n], w[:, n:], t_run, p_run), z)
    gT, hT = _grad_hess(lambda w: cost(w, None, t_end, p_end), x[:, T])
    us = game.control_slices[i]
    own = slice(n + us.start, n + us.stop)
    if convexify:
        hx, hu = project_psd(h[:, :n, :n]), project_psd(h[:, own, own])
        h = h.clone()  # the projected blocks replace the raw ones (autograd-safe)
        h[:, :n, :n] = hx
        h[:, own, own] = hu
        hT = project_psd(hT)
    floor = torch.zeros(M, dtype=x.dtype, device=x.device)
    floor[us] = control_floor
    R = h[:, n:, n:] + torch.diag(floor)
    shape = (b, T)
    return {
        "Q": h[:, :n, :n].reshape(*shape, n, n),
        "l": g[:, :n].reshape(*shape, n),
        "R": R.reshape(*shape, M, M),
        "H": h[:, n:, :n].reshape(*shape, M, n),
        "r": g[:, n:].reshape(*shape, M),
        "Q_T": hT,
        "l_T": gT,
    }


def _scatter(parts: list[tuple[Tensor, list[int]]], S: int, size: int, like: Tensor) -> Tensor:
    """sum_k of values (S, K_k) added at flat coordinates idx_k (K_k,) of a (S, size)
    zero tensor, in one out-of-place ``index_add`` whose backward is one gather
    (:func:`madg.solve.scatter.scatter_columns`)."""
    if not parts:
        return like.new_zeros(S, size)
    vals = torch.cat([v for v, _ in parts], dim=1)
    idx = torch.tensor([k for _, ix in parts for k in ix], device=like.device)
    return scatter_columns(vals, idx, size)


def _feature_blocks(
    cost: Any, x: Tensor, u: Tensor | None, t: Tensor, params: dict[str, Tensor],
    convexify: bool,
) -> dict[str, Tensor]:
    """Gradient (S, d) and Hessian (S, d, d) over z = (x, u) (d = n, or n + M with a
    control) of a feature cost whose features have closed-form derivatives, out of place
    (autograd-friendly), projected per feature as the forward solver does: the local
    block where some local feature is not convex (or its weight negative), each pair's
    2x2 Hessian in closed form; returned as the blocks of :func:`_split`."""
    n = x.shape[-1]
    z = x if u is None else torch.cat([x, u], dim=-1)
    S, d = z.shape
    w = params["weights"]
    if u is None and not cost.terminal:
        return _split([], [], S, n, d, z)
    local = [(k, f) for k, f in enumerate(cost.features) if hasattr(f, "inputs")]
    pairs = [(k, f) for k, f in enumerate(cost.features) if not hasattr(f, "inputs")]
    if u is None:
        local = [(k, f) for k, f in local if all(c < n for c in f.inputs(n))]
    gparts: list[tuple[Tensor, list[int]]] = []
    hparts: list[tuple[Tensor, list[int]]] = []
    if local:
        coords = sorted({c for _, f in local for c in f.inputs(n)})
        pos = {c: j for j, c in enumerate(coords)}
        convex = all(getattr(f, "convex", False) for _, f in local) and bool(
            (w[:, [k for k, _ in local]] >= 0).all()
        )
        project = convexify and not convex
        xx, uu = z[:, :n], (None if u is None else z[:, n:])
        c = len(coords)
        block_parts: list[tuple[Tensor, list[int]]] = []
        for k, f in local:
            gk, hk = f.derivatives(xx, uu, t, params)
            ins = list(f.inputs(n))
            gparts.append((w[:, k, None] * gk, ins))
            hk = (w[:, k, None, None] * hk).flatten(1)
            if project:
                block_parts.append((hk, [pos[a] * c + pos[e] for a in ins for e in ins]))
            else:
                hparts.append((hk, [a * d + e for a in ins for e in ins]))
        if project:
            block = project_psd(_scatter(block_parts, S, c * c, z).view(S, c, c))
            hparts.append((block.flatten(1), [a * d + e for a in coords for e in coords]))
    for k, f in pairs:
        p0 = f.position[0]
        others = [o[0] for o in f.others]
        delta = x[:, p0 : p0 + 2].unsqueeze(1) - torch.stack(
            [x[:, o : o + 2] for o in others], dim=1
        )
        gd, hd = f.pair_derivatives(delta, params)
        gd = w[:, k, None, None] * gd
        hd = w[:, k, None, None, None] * hd
        if convexify:
            hd = project_psd2(hd)  # out of place, as autograd needs
        for j, o in enumerate(others):
            # d/dp_i = gd, d/dp_j = -gd; Hessian [[h, -h], [-h, h]].
            pi, oj = [p0, p0 + 1], [o, o + 1]
            gj, hj = gd[:, j], hd[:, j].flatten(1)
            gparts += [(gj, pi), (-gj, oj)]
            hparts += [(hj, [a * d + e for a in pi for e in pi]),
                       (-hj, [a * d + e for a in pi for e in oj]),
                       (-hj, [a * d + e for a in oj for e in pi]),
                       (hj, [a * d + e for a in oj for e in oj])]
    return _split(gparts, hparts, S, n, d, z)


def _split(gparts: list[tuple[Tensor, list[int]]], hparts: list[tuple[Tensor, list[int]]],
           S: int, n: int, d: int, like: Tensor) -> dict[str, Tensor]:
    """The blocks l (S, n), r (S, d-n), Q (S, n, n), H (S, d-n, n), R (S, d-n, d-n) of the
    gradient and Hessian terms (values at flat coordinates of z and z z'), each placed by
    its own ``index_add`` (no slices of a whole Hessian: their backward would write a
    zero Hessian per slice)."""
    m = d - n
    out: dict[str, list[tuple[Tensor, list[int]]]] = {k: [] for k in ("l", "r", "Q", "H", "R")}
    for v, ix in gparts:
        for key, lo, hi in (("l", 0, n), ("r", n, d)):
            sel = [j for j, a in enumerate(ix) if lo <= a < hi]
            if sel:
                vv = v if len(sel) == len(ix) else v[:, sel]
                out[key].append((vv, [ix[j] - lo for j in sel]))
    for v, ix in hparts:
        rc = [divmod(k, d) for k in ix]
        # (block, its rows, its columns, its width): Q = xx, H = ux, R = uu
        for key, (r0, r1), (c0, c1) in (("Q", (0, n), (0, n)), ("H", (n, d), (0, n)),
                                         ("R", (n, d), (n, d))):
            sel = [j for j, (a, e) in enumerate(rc) if r0 <= a < r1 and c0 <= e < c1]
            if sel:
                vv = v if len(sel) == len(ix) else v[:, sel]
                out[key].append((vv, [(rc[j][0] - r0) * (c1 - c0) + rc[j][1] - c0
                                      for j in sel]))
    sizes = {"l": (n,), "r": (m,), "Q": (n, n), "H": (m, n), "R": (m, m)}
    return {k: _scatter(out[k], S, math.prod(sizes[k]), like).view(S, *sizes[k])
            for k in out if m > 0 or k in ("l", "Q")}


def _structured_blocks(
    game: Game, i: int, x: Tensor, u: Tensor, convexify: bool, control_floor: float
) -> dict[str, Tensor]:
    """Agent i's expansion blocks (as :func:`_generic_cost_blocks`) of a closed-form
    feature cost."""
    b, T1, n = x.shape
    T = T1 - 1
    M = u.shape[-1]
    cost: Any = game.agents[i].cost
    xf = x[:, :T].reshape(b * T, n)
    t_run = torch.arange(T, device=x.device, dtype=x.dtype).repeat(b)
    t_end = torch.full((b,), float(T), device=x.device, dtype=x.dtype)
    p_run, p_end = _flat(game, i, b, T), _flat(game, i, b, 1, offset=T)
    run = _feature_blocks(cost, xf, u.reshape(b * T, M), t_run, p_run, convexify)
    end = _feature_blocks(cost, x[:, T], None, t_end, p_end, convexify)
    us = game.control_slices[i]
    floor = torch.zeros(M, dtype=x.dtype, device=x.device)
    floor[us] = control_floor
    R = run["R"] + torch.diag(floor)
    return {
        "Q": run["Q"].reshape(b, T, n, n),
        "l": run["l"].reshape(b, T, n),
        "R": R.reshape(b, T, M, M),
        "H": run["H"].reshape(b, T, M, n),
        "r": run["r"].reshape(b, T, M),
        "Q_T": end["Q"],
        "l_T": end["l"],
    }


def differentiable_expansion(
    game: Game, x: Tensor, u: Tensor, settings: SolverSettings | None = None
) -> tuple[LQGame, Tensor]:
    """The LQ game in deviation coordinates around (x (B, T+1, n), u (B, T, M)) with the
    forward solver's convexification and control floor (``settings``), differentiable in
    x, u and every parameter of the game (module docstring). Written out of place (the
    solver's in-place writes into its stage storage cost a copy of that storage per write
    in the backward pass). Returns the LQ game and a (B,) mask of games whose expansion
    is not finite (those hold placeholders)."""
    settings = settings or SolverSettings()
    T = x.shape[1] - 1
    with torch.enable_grad():
        A, Bm = _dynamics_jacobians(game, x[:, :T], u)
        fields: dict[str, list[Tensor]] = {k: [] for k in ("Q", "l", "R", "H", "r", "Q_T", "l_T")}
        for i, agent in enumerate(game.agents):
            expand = _structured_blocks if _closed_form_cost(agent.cost) else _generic_cost_blocks
            blocks = expand(game, i, x, u, settings.convexify, settings.control_regularization)
            for k, v in blocks.items():
                fields[k].append(v)
        stacked = {k: torch.stack(v, dim=-3 if k in ("Q", "R", "H", "Q_T") else -2)
                   for k, v in fields.items()}
    nonfinite = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for v in (A, Bm, *stacked.values()):
        # a sum is NaN or infinite where any entry is (one reduction, no mask tensor)
        nonfinite |= ~torch.isfinite(v.detach().flatten(1).sum(1))
    out: dict[str, Tensor] = {"A": A, "B": Bm, **stacked}
    if bool(nonfinite.any()):
        keep = ~nonfinite
        for k, v in list(out.items()):
            mask = keep.view(-1, *([1] * (v.ndim - 1)))
            out[k] = torch.where(mask, v, torch.zeros_like(v))
        eye = torch.eye(out["R"].shape[-1], dtype=x.dtype, device=x.device)
        out["R"] = out["R"] + (~keep).to(x.dtype).view(-1, 1, 1, 1, 1) * eye
    return LQGame.trusted(control_dims=game.control_dims, **out), nonfinite


def shift_states(lq: LQGame, mu: Tensor) -> LQGame:
    """The Levenberg-Marquardt shift of the forward solver: every agent's stage and
    terminal state Hessians + mu_b I (gradients untouched), out of place."""
    n = lq.Q.shape[-1]
    eye = torch.eye(n, dtype=lq.Q.dtype, device=lq.Q.device)
    return LQGame.trusted(
        A=lq.A, B=lq.B, Q=lq.Q + mu.view(-1, 1, 1, 1, 1) * eye, l=lq.l, R=lq.R,
        H=lq.H, r=lq.r, Q_T=lq.Q_T + mu.view(-1, 1, 1, 1) * eye, l_T=lq.l_T,
        control_dims=lq.control_dims,
    )


@dataclass(frozen=True)
class RegularizedLQ:
    """An LQ solve with the forward solver's per-game shift.

    Attributes:
        solution: the LQ solution of the shifted game (differentiable).
        shift: (B,) the state shift mu used per game (settings.state_regularization, grown
            tenfold from 1e-3 while an agent's own-control problem was ill-posed).
        ok: (B,) the shifted game is well-posed (and its expansion was finite).
    """

    solution: LQSolution
    shift: Tensor
    ok: Tensor


def solve_lq_autograd(lq: LQGame) -> LQSolution:
    """:func:`madg.solve.solve_lq_game` (``keep_values=False``, no covariance) written for
    reverse-mode autodiff: the same homogeneous recursion (``madg/solve/lq.py``), with
    each step's results kept in lists and stacked once, where the solver writes them into
    preallocated buffers (whose backward copies the whole buffer once per step: O(T^2))."""
    A, Bm = lq.A, lq.B
    b, T, n, _ = A.shape
    N, M = lq.num_agents, int(Bm.shape[-1])
    n1, D = n + 1, n + 1 + M
    dev, dt = A.device, A.dtype
    owner = torch.repeat_interleave(
        torch.arange(N, device=dev), torch.tensor(lq.control_dims, device=dev)
    )
    block = owner.unsqueeze(0) == owner.unsqueeze(1)
    C = homogeneous_stage(lq)  # (b, T, N, D, D)
    # Steps by unbind (its backward stacks once; indexing would copy per step).
    Ct = C.permute(1, 0, 3, 2, 4).unbind(0)  # T x (b, D_row, N, D_col)
    V = A.new_zeros(b, N, n1, n1)
    V = torch.cat([torch.cat([lq.Q_T, lq.l_T.unsqueeze(-1)], -1),
                   torch.cat([lq.l_T.unsqueeze(-2), V[..., :1, :1]], -1)], -2)
    V = V.transpose(1, 2)  # (b, n+1, N, n+1)
    top = torch.cat([A, A.new_zeros(b, T, n, 1), Bm], -1)
    last = A.new_zeros(b, T, 1, D)
    last[..., 0, n] = 1.0
    W = torch.cat([top, last], -2).transpose(0, 1).unbind(0)  # T x (b, n+1, D)
    eye1 = torch.eye(n1, dtype=dt, device=dev).expand(b, n1, n1)
    urows = n1 + torch.arange(M, device=dev)
    gather = (((urows * N + owner) * D).unsqueeze(1) + torch.arange(D, device=dev)).flatten()
    sols, rows_l, infos = [], [], []
    for t in range(T - 1, -1, -1):
        Wt = W[t]
        G = torch.bmm(Wt.mT, V.reshape(b, n1, N * n1)).view(b, D * N, n1)
        Qf = torch.bmm(G, Wt).view(b, D, N, D) + Ct[t]
        rows = Qf.reshape(b, D * N * D).index_select(1, gather).view(b, M, D)
        sol, info = torch.linalg.solve_ex(rows[..., n1:], rows[..., :n1])
        K = torch.cat([eye1, -sol], dim=-2)
        QK = torch.bmm(Qf.reshape(b, D * N, D), K).view(b, D, N * n1)
        V = torch.bmm(K.mT, QK).view(b, n1, N, n1)
        V = 0.5 * (V + V.permute(0, 3, 2, 1))
        sols.append(sol)
        rows_l.append(rows)
        infos.append(info)
    sol_all = torch.stack(sols[::-1], 1)  # (b, T, M, n+1)
    rows_all = torch.stack(rows_l[::-1], 1)  # (b, T, M, D)
    info_all = torch.stack(infos[::-1], 1)
    P, a = sol_all[..., :n], sol_all[..., n]
    S, y = rows_all[..., n1:], rows_all[..., n]
    own = torch.where(block, S, torch.zeros((), dtype=dt, device=dev))
    own = 0.5 * (own + own.transpose(-1, -2))
    with torch.no_grad():
        _, cinfo = torch.linalg.cholesky_ex(own)
        ok = (info_all == 0).all(1) & (cinfo == 0).all(1)
        ok &= torch.isfinite(P).flatten(1).all(1) & torch.isfinite(a).flatten(1).all(1)
    Vb = V.permute(0, 2, 1, 3)  # (b, N, n+1, n+1)
    return LQSolution(
        P=P, a=a, Z=Vb[:, None, :, :n, :n], zeta=Vb[:, None, :, :n, n], covariance=None,
        ok=ok, control_gradient=y, own_hessian=own,
    )


def _needs_graph(lq: LQGame) -> bool:
    return torch.is_grad_enabled() and any(
        v is not None and v.requires_grad
        for v in (lq.A, lq.B, lq.Q, lq.l, lq.R, lq.Q_T, lq.l_T, lq.H, lq.r)
    )


def _detached(lq: LQGame) -> LQGame:
    kw: dict[str, Any] = {"control_dims": lq.control_dims}
    for k in ("A", "B", "Q", "l", "R", "Q_T", "l_T", "H", "r"):
        v = getattr(lq, k)
        kw[k] = None if v is None else v.detach()
    return LQGame.trusted(**kw)


def solve_regularized(
    lq: LQGame, settings: SolverSettings, temperature: float | None = None,
    mu: Tensor | None = None,
) -> RegularizedLQ:
    """Solve ``lq`` with the forward solver's Levenberg-Marquardt rule: per game the
    smallest shift mu_b 10^k (k = 0..max_regularization_increases, mu from 1e-3) that makes
    every agent's problem well-posed, found outside autograd, then one solve in the graph
    (with ``mu`` given, that shift is used as it is)."""
    b = lq.A.shape[0]
    tau = settings.temperature if temperature is None else temperature
    if mu is None:
        mu = lq.A.new_full((b,), settings.state_regularization)
        first = lq if bool((mu == 0).all()) else shift_states(lq, mu)
        if _needs_graph(first) and compiled_lq_serves(first):
            # the compiled solve is its own probe: a second solve only where it failed
            sol = solve_lq_compiled(first)
            if bool(sol.ok.all()):
                return RegularizedLQ(solution=sol, shift=mu, ok=sol.ok)
        with torch.no_grad():
            plain = _detached(lq)

            def probe(m: Tensor) -> Tensor:
                g = plain if bool((m == 0).all()) else shift_states(plain, m)
                return solve_lq_game(g, tau, check=False, keep_values=False,
                                     covariance=False).ok

            mu, _ = grow_shift(mu, probe(mu), probe, settings.max_regularization_increases)
    shifted = lq if bool((mu == 0).all()) else shift_states(lq, mu)
    if _needs_graph(shifted):
        sol = solve_lq_compiled(shifted) if compiled_lq_serves(shifted) else \
            solve_lq_autograd(shifted)
    else:
        sol = solve_lq_game(shifted, tau, check=False, keep_values=False, covariance=False)
    return RegularizedLQ(solution=sol, shift=mu, ok=sol.ok)
