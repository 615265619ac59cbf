"""The LQ approximation of a game as a differentiable function of the trajectory and of
every parameter (private parameter tensors, tensors inside costs and dynamics, the
parameters of ``torch.nn.Module`` costs and dynamics).

The forward solver's expansion is built for speed: its autodiff derivatives of learned
costs are detached, and float64 CPU tensors outside autograd take compiled kernels. The
equilibrium likelihood and the implicit gradient of :func:`madg.solve.solve_game` need the
same LQ game as a function autograd can differentiate, so this module

* reuses the solver's expansion (:func:`madg.solve.approximate.expand_game`) on its torch
  path for the agents whose costs it differentiates in closed form (feature costs whose
  every feature has closed-form derivatives: all of :mod:`madg.game.costs`), and dynamics
  with closed-form ``jacobians``: those derivatives are torch expressions of the
  trajectory and the parameters, so autograd differentiates through them, and the
  per-feature PSD projection is the forward solver's own;
* re-expands every other cost (a network, a :class:`madg.game.QuadraticCost`, a feature
  without closed-form derivatives) and every other dynamics model by reverse-over-reverse
  autodiff with ``create_graph=True``, with the forward solver's projection of such costs
  (an eigenvalue clip of the state block and of the own-control block, only where a block
  is indefinite) and the same control floor.

A feature cost with a feature lacking closed-form derivatives is therefore projected as a
whole (state block, own-control block) rather than per feature; for convex costs the two
agree. Gradients through a projection are those of the projected (regularised) objective.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from madg.game.game import Game

# The one solver internal used here (expand_game; rename at merges).
from madg.solve.approximate import expand_game
from madg.solve.ilq import SolverSettings
from madg.solve.lq import LQGame, LQSolution, solve_lq_game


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
    untouched elsewhere; differentiable (eigh) where it clips."""
    d = h.shape[-1]
    flat = h.reshape(-1, d, d)
    eye = torch.eye(d, dtype=h.dtype, device=h.device)
    with torch.no_grad():
        tol = 1e-9 * (1.0 + flat.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
        _, info = torch.linalg.cholesky_ex(flat + tol[:, None, None] * eye)
        bad = torch.nonzero(info != 0).flatten()
    if bad.numel() == 0:
        return h
    w, V = torch.linalg.eigh(flat.index_select(0, bad))
    fixed = (V * w.clamp(min=0.0).unsqueeze(-2)) @ V.transpose(-1, -2)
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


def differentiable_expansion(
    game: Game, x: Tensor, u: Tensor, settings: SolverSettings | None = None
) -> tuple[LQGame, Tensor]:
    """The LQ game in deviation coordinates around (x (B, T+1, n), u (B, T, M)) with the
    forward solver's convexification and control floor (``settings``), differentiable in
    x, u and every parameter of the game (module docstring). Returns the LQ game and a
    (B,) mask of games whose expansion is not finite (those hold placeholders)."""
    settings = settings or SolverSettings()
    T = x.shape[1] - 1
    generic = [not _closed_form_cost(a.cost) for a in game.agents]
    jac_free = any(getattr(a.dynamics, "jacobians", None) is None for a in game.agents)
    with torch.enable_grad():
        # An input that needs gradients keeps the solver's expansion on its torch path.
        xg = x if x.requires_grad else x.detach().requires_grad_(True)
        base, bad = expand_game(
            game, xg, u, settings.convexify, settings.control_regularization
        )
        if not (any(generic) or jac_free):
            return base, bad
        A, Bm = base.A, base.B
        if jac_free:
            A, Bm = _dynamics_jacobians(game, x[:, :T], u)
        fields: dict[str, list[Tensor]] = {k: [] for k in ("Q", "l", "R", "H", "r", "Q_T", "l_T")}
        zeros_H = base.Q.new_zeros(*base.R.shape[:-1], base.Q.shape[-1])
        zeros_r = base.R.new_zeros(base.R.shape[:-1])
        for i in range(game.num_agents):
            if generic[i]:
                blocks = _generic_cost_blocks(
                    game, i, x, u, settings.convexify, settings.control_regularization
                )
            else:
                H = base.H if base.H is not None else zeros_H
                r = base.r if base.r is not None else zeros_r
                blocks = {
                    "Q": base.Q[:, :, i], "l": base.l[:, :, i], "R": base.R[:, :, i],
                    "H": H[:, :, i], "r": r[:, :, i], "Q_T": base.Q_T[:, i],
                    "l_T": base.l_T[:, i],
                }
            for k, v in blocks.items():
                fields[k].append(v)
        stacked = {k: torch.stack(v, dim=-3 if k in ("Q", "R", "H", "Q_T") else -2)
                   for k, v in fields.items()}
    nonfinite = bad.clone()
    for v in (A, Bm, *stacked.values()):
        nonfinite |= ~torch.isfinite(v.detach().flatten(1)).all(1)
    keep = ~nonfinite
    out: dict[str, Tensor] = {}
    for k, v in (("A", A), ("B", Bm), *stacked.items()):
        mask = keep.view(-1, *([1] * (v.ndim - 1)))
        out[k] = torch.where(mask, v, torch.zeros_like(v))
    eye = torch.eye(out["R"].shape[-1], dtype=x.dtype, device=x.device)
    out["R"] = out["R"] + (~keep).to(x.dtype).view(-1, 1, 1, 1, 1) * eye
    lq = LQGame.trusted(control_dims=game.control_dims, **out)
    return lq, nonfinite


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
        with torch.no_grad():
            plain = _detached(lq)
            probe = plain if bool((mu == 0).all()) else shift_states(plain, mu)
            ok = solve_lq_game(probe, tau, check=False, keep_values=False, covariance=False).ok
            for _ in range(settings.max_regularization_increases):
                if bool(ok.all()):
                    break
                mu = torch.where(ok, mu, torch.clamp(mu * 10.0, min=1e-3))
                ok = solve_lq_game(
                    shift_states(plain, mu), tau, check=False, keep_values=False,
                    covariance=False,
                ).ok
    shifted = lq if bool((mu == 0).all()) else shift_states(lq, mu)
    sol = solve_lq_game(shifted, tau, check=False, keep_values=False, covariance=False)
    return RegularizedLQ(solution=sol, shift=mu, ok=sol.ok)
