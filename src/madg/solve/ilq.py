"""Iterative-LQ solver for the entropic cost equilibrium (ECE) of nonlinear games.

Batched over B games (their own initial states and private parameters). Each iteration
(Fridovich-Keil et al., "Efficient iterative linear-quadratic approximations for
nonlinear multi-player general-sum differential games", ICRA 2020; MaxEnt-MADG Alg. 1):

1. linearize the dynamics and quadratize every agent's cost around the nominal
   trajectory (x_bar, u_bar) with autodiff, keeping control gradients and cross terms;
   project indefinite Hessians onto the PSD cone, plus an adaptive Levenberg-Marquardt
   shift per game where an agent's own-control problem is still ill-posed;
2. solve the LQ game in deviation coordinates: du_t = -P_t dx_t - a_t;
3. line search: u_t = u_bar_t - P_t (x_t - x_bar_t) - alpha a_t rolled out through the
   true dynamics. The iteration's fixed point is a = 0, where S a = y = 0: every agent's
   Q-function is stationary in its own control (first-order conditions). The merit is
   that equilibrium residual, rho = max_t ||y_t||_inf of the LQ game at the candidate
   (a gradient, not the curvature-scaled step a, which a stiff cost such as a smoothed
   norm near its kink makes tiny far from the equilibrium): a step is accepted
   only if it lowers rho, else shorter steps alpha = 2^-k are tried, k = 1..K in one
   batched call when few games need them, else k = 1..3 first (where nearly all
   accepted steps lie) and then the rest. The candidate's expansion is the next
   iteration's, so an accepted step costs nothing extra. When no step makes progress
   (a symmetric stand-off, say), the best of the short steps 2^-4 .. 2^-K is taken
   anyway a bounded number of times before the game is stalled.

A game has converged when rho < tolerance. Games stop independently: converged, stalled
(no step size makes progress) or failed (non-finite rollout, singular coupled system),
each reported per game; they are never returned as silent NaN. Which batched calls
try a game's candidates depends on the other games of the batch, but the decision does
not (the first step that makes progress, else the forced step above, counted once per
iteration), so a game's solution does not depend on which games share its batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from madg.errors import MadgError, ShapeError
from madg.game.game import Game
from madg.solve import kernels
from madg.solve.expand import StageWorkspace, expand_and_solve, l2_merit
from madg.solve.lq import LQSolution, ece_covariance
from madg.solve.shift import lowered_shift
from madg.solve.solution import GameSolution, SolverSettings, total_costs

__all__ = ["GameSolution", "SolverSettings", "solve_game", "total_costs"]


def rollout(
    game: Game,
    x0: Tensor,
    xbar: Tensor,
    ubar: Tensor,
    P: Tensor,
    a: Tensor,
    alpha: Tensor,
    index: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Closed-loop rollout of u_t = u_bar_t - P_t (x_t - x_bar_t) - alpha a_t, one per
    step size in alpha (K,), of the games ``index`` (K,) of x0, xbar, ubar, P and a
    (every game once when None). In torch it is written u_t = f_t - P_t x_t with the
    feedforward f_t = u_bar_t + P_t x_bar_t - alpha a_t of every step computed at once."""
    compiled = kernels.rollout(game, x0, xbar, ubar, P, a, alpha, index)
    if compiled is not None:
        return compiled
    if index is not None:
        x0, xbar, ubar, P, a = x0[index], xbar[index], ubar[index], P[index], a[index]
    T = ubar.shape[1]
    ff = ubar + (P @ xbar[:, :T].unsqueeze(-1)).squeeze(-1) - alpha[:, None, None] * a
    x = x0
    xs, us = [x0], []
    for t in range(T):
        ut = torch.baddbmm(ff[:, t].unsqueeze(-1), P[:, t], x.unsqueeze(-1), alpha=-1.0)
        ut = ut.squeeze(-1)
        us.append(ut)
        x = game.step(x, ut)
        xs.append(x)
    return torch.stack(xs, dim=1), torch.stack(us, dim=1)


def _warm_nominal(
    game: Game, x0: Tensor, warm_start: GameSolution | Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """The nominal (x_bar, u_bar) and gains P whose closed-loop rollout from x0,
    u_t = u_bar_t - P_t (x_t - x_bar_t), is the first iterate: zero controls, the given
    controls (B, T, M) or (T, M) (open loop, P None) or a previous solution's feedback
    policy, checked against the game."""
    b, T, M = x0.shape[0], game.horizon, game.control_dim
    if warm_start is None:
        return x0.new_zeros(b, T + 1, game.state_dim), x0.new_zeros(b, T, M), None
    if isinstance(warm_start, GameSolution):
        ws = warm_start
        if ws.batch_size != b or ws.horizon != T or ws.gains.shape[-2:] != (M, game.state_dim):
            raise ShapeError(
                f"warm start has batch {ws.batch_size}, horizon {ws.horizon}; the game needs "
                f"batch {b}, horizon {T}, M={M}, n={game.state_dim}"
            )
        return ws.states.to(x0), ws.controls.to(x0), ws.gains.to(x0)
    u = warm_start.to(x0)
    if u.ndim == 2:
        u = u.unsqueeze(0).expand(b, -1, -1)
    if tuple(u.shape) != (b, T, M):
        raise ShapeError(f"warm-start controls must be (B={b}, T={T}, M={M}), got {tuple(u.shape)}")
    if not torch.isfinite(u).all():
        raise ShapeError("warm-start controls contain NaN or inf")
    return x0.new_zeros(b, T + 1, game.state_dim), u, None


def _initial_controls(
    game: Game, x0: Tensor, warm_start: GameSolution | Tensor | None
) -> tuple[Tensor, Tensor]:
    """The first iterate's states and controls (:func:`_warm_nominal`, rolled out)."""
    xbar, ubar, P = _warm_nominal(game, x0, warm_start)
    if P is None:
        return game.rollout(x0, ubar), ubar
    zeros = x0.new_zeros(x0.shape[0])
    return rollout(game, x0, xbar, ubar, P, ubar.new_zeros(ubar.shape), zeros)


@dataclass
class _Iterate:
    """The current iterate of every game (updated by accepted steps: in place, or by
    replacing a field when every game takes a step, so read the fields afresh)."""

    x: Tensor
    u: Tensor
    P: Tensor
    a: Tensor
    Z: Tensor
    zeta: Tensor
    own: Tensor
    res: Tensor
    mu: Tensor
    Pa: Tensor | None = None
    """[P | a] (B, T, M, n+1), of which P and a are views, on the fused path."""
    conv: Tensor | None = None
    """The equilibrium residual max_t ||y_t||_inf where ``res`` is another merit
    (``SolverSettings.merit``); None: ``res`` is it."""


_FEW_CANDIDATES = 256
"""Below this many step candidates a batched call costs about its fixed overhead."""

_FORCED_FROM = 4
"""Forced steps (no step size makes progress) are chosen among 2^-4 .. 2^-K."""


def _line_search_round(
    game: Game,
    x0: Tensor,
    idx: Tensor,
    alpha: Tensor,
    it: _Iterate,
    settings: SolverSettings,
    group: int = 1,
    force: Tensor | None = None,
    workspace: StageWorkspace | None = None,
    force_from: int = 0,
    bar: Tensor | None = None,
    bold: Tensor | None = None,
    plan: kernels.FusedPlan | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Try the steps ``alpha`` for the games ``idx`` (which may repeat, in consecutive
    groups of ``group`` candidates per game, longest step first). Accept, per game, the
    first candidate that lowers the residual; return the games with none, per game the
    candidate taken (-1: none) and whether the game made a forced attempt. Games flagged
    in ``force`` (one flag per game) with no such candidate instead take their
    lowest-residual finite candidate among those from ``force_from`` on, even without
    progress (a non-monotone escape from a stall): an attempt, taken unless that
    candidate is more than 10x worse. ``bar`` (one per candidate), when given, is the
    residual a candidate must beat instead. Games flagged in ``bold`` (which have crept
    before) force the longest candidate within twice the residual instead of the lowest
    (a watchdog step, not another creep). With a ``plan`` (the fused kernel serves the
    game) each candidate is one step of one compiled call."""
    # Every game once, in order (idx comes sorted from nonzero): no gathers.
    whole = group == 1 and idx.numel() == it.x.shape[0]
    mu_try = lowered_shift(it.mu if whole else it.mu[idx], settings.state_regularization)
    csol: LQSolution | kernels.Candidates
    if plan is not None and it.Pa is not None:
        csol = plan.evaluate(it.x, it.u, it.Pa, idx, alpha, mu_try)
        xc, uc, cres, cmu = csol.x, csol.u, csol.residual, csol.mu
        cl2 = csol.residual_l2
    else:
        if whole:
            sub = game
            xc, uc = rollout(game, x0, it.x, it.u, it.P, it.a, alpha)
        else:
            sub = game.select(idx) if game.batch_size > 1 else game
            xc, uc = rollout(sub, x0, it.x, it.u, it.P, it.a, alpha, index=idx)
        csol, cres, cmu = expand_and_solve(sub, xc, uc, mu_try, settings, workspace)
        cl2 = l2_merit(csol, cres) if it.conv is not None else cres
    cconv = None
    if it.conv is not None:  # decisions on the l2 merit, convergence on the max
        cconv, cres = cres, cl2
    if bar is None:
        bar = it.res if whole else it.res[idx]
    if group == 1:  # one candidate per game (the full steps): it is the first
        games = idx
        any_ok = cres < bar
        first = torch.zeros_like(idx)
    else:
        games = idx.view(-1, group)[:, 0]
        ok = (cres < bar).view(-1, group)
        any_ok = ok.any(1)
        first = torch.argmax(ok.to(torch.int8), dim=1)  # first accepted candidate per game
    attempted = torch.zeros_like(any_ok)
    if force is not None:
        attempted = force & ~any_ok
        cr = cres.view(-1, group)[:, force_from:]
        best = torch.argmin(cr, dim=1)
        best = best + force_from
        if bold is not None:  # the longest of all the group's candidates within 2x
            within = cres.view(-1, group) < 2.0 * it.res[games].unsqueeze(1)
            longest = torch.argmax(within.to(torch.int8), dim=1)
            best = torch.where(bold & within.any(1), longest, best)
        best_res = cres.view(-1, group).gather(1, best.unsqueeze(1)).squeeze(1)
        # A forced step may worsen the residual, but not by more than 10x (no divergence).
        take = force & ~any_ok & (best_res < 10.0 * it.res[games])
        first = torch.where(take, best, first)
        any_ok = any_ok | take
    if whole and bool(any_ok.all()):  # every game takes its one candidate
        it.x, it.u, it.P, it.a, it.Z = xc, uc, csol.P, csol.a, csol.Z
        it.zeta, it.own, it.res, it.mu = csol.zeta, csol.own_hessian, cres, cmu
        if cconv is not None:
            it.conv = cconv
        if isinstance(csol, kernels.Candidates):
            it.Pa = csol.Pa
        return games[:0], first, attempted
    taken = torch.where(any_ok, first, torch.full_like(first, -1))
    pick = torch.arange(games.numel(), device=idx.device) * group + first
    acc, tgt = pick[any_ok], games[any_ok]
    it.x[tgt], it.u[tgt] = xc[acc], uc[acc]
    if isinstance(csol, kernels.Candidates) and it.Pa is not None:
        it.Pa[tgt] = csol.Pa[acc]  # P and a are its views
    else:
        it.P[tgt], it.a[tgt] = csol.P[acc], csol.a[acc]
    it.Z[tgt] = csol.Z[acc]
    it.zeta[tgt], it.own[tgt] = csol.zeta[acc], csol.own_hessian[acc]
    it.res[tgt], it.mu[tgt] = cres[acc], cmu[acc]
    if it.conv is not None and cconv is not None:
        it.conv[tgt] = cconv[acc]
    return games[~any_ok], taken, attempted


def _watchdog(worse: Tensor, settings: SolverSettings) -> Tensor | None:
    """Games whose forced steps are watchdog steps (``settings.watchdog_after``)."""
    if not settings.watchdog_after:
        return None
    return worse >= settings.watchdog_after

def _steady(r: Tensor, r_prev: Tensor, iterations: Tensor, lo: float, after: int) -> Tensor:
    """Games in a steady linear regime after ``after`` iterations: their last two full
    steps shrank the residual by nearly the same ratio, in [``lo``, 0.99]."""
    steady = (r >= lo) & (r <= 0.99) & ((r - r_prev).abs() <= 0.05 * r)
    return steady & (iterations >= after)


def solve_game(
    game: Game,
    x0: Tensor,
    settings: SolverSettings | None = None,
    warm_start: GameSolution | Tensor | None = None,
) -> GameSolution:
    """Solve a batch of games for their entropic cost equilibria.

    Args:
        game: the game; its params are batch-first with batch B (or 1, shared).
        x0: (B, n) initial joint states (or (n,) for one game).
        settings: solver settings (defaults: :class:`SolverSettings`; under its default
            merit, games that end unconverged are retried: :mod:`madg.solve.retry`).
        warm_start: a previous solution (its feedback policy is rolled out from x0) or
            nominal controls (B, T, M); default zero controls.

    Returns:
        The per-game :class:`GameSolution` with convergence flags and iteration counts.
    """
    given = settings or SolverSettings()
    settings = given.for_agents(game.num_agents)
    # Inputs that need gradients: implicit differentiation of the equilibrium.
    from madg.solve.implicit import needs_gradient, solve_game_differentiable

    if needs_gradient(game, x0):
        return solve_game_differentiable(game, x0, settings, warm_start)
    # One thread count for every kernel call of this solve (torch's at its start).
    with kernels.threads(torch.get_num_threads()):
        sol = _solve(game, x0, settings, warm_start)
        if given.merit == "auto" and given.watchdog_after is None:
            from madg.solve.retry import retry_unconverged

            sol = retry_unconverged(game, x0, settings, warm_start, sol)
    return sol


def _solve(
    game: Game, x0: Tensor, settings: SolverSettings, warm_start: GameSolution | Tensor | None
) -> GameSolution:
    """:func:`solve_game` with its settings resolved (``for_agents``)."""
    after, rate = settings.extrapolate_after, settings.extrapolate_rate
    if after is None or rate is None:
        raise MadgError("extrapolation settings not resolved (SolverSettings.for_agents)")
    extrapolates = settings.max_extrapolation > 1.0
    with torch.no_grad():
        x0 = game.check_state(x0)
    b, T, M, n = x0.shape[0], game.horizon, game.control_dim, game.state_dim
    mu = x0.new_full((b,), settings.state_regularization)
    # One stage buffer for every expansion of this solve (each is solved before the next).
    workspace = StageWorkspace()
    # Games of built-in models and features: every candidate in one compiled call.
    plan = kernels.FusedPlan.build(
        game, x0, settings.convexify, settings.control_regularization,
        settings.divergence_threshold, settings.max_regularization_increases,
    )
    first = None
    if plan is not None:
        # The first iterate's rollout (of zero controls, the warm start's controls or its
        # feedback policy) in the same call as its expansion and LQ solve.
        xbar, ubar, gains = _warm_nominal(game, x0, warm_start)
        nominal_Pa = x0.new_zeros(b, T, M, n + 1)
        if gains is not None:
            nominal_Pa[..., :n] = gains
        first = plan.evaluate(xbar.detach().contiguous(), ubar.detach().contiguous(),
                              nominal_Pa, torch.arange(b), x0.new_zeros(b), mu)
        xbar, ubar = first.x, first.u
    else:
        xbar, ubar = _initial_controls(game, x0, warm_start)
        xbar, ubar = xbar.detach(), ubar.detach()
    if first is not None and bool(torch.isfinite(first.residual).all()):
        state = _Iterate(xbar, ubar, first.P, first.a, first.Z, first.zeta,
                         first.own_hessian, first.residual, first.mu, first.Pa)
        l2_first = first.residual_l2
    else:
        # (A game that fails at its first iterate keeps the placeholder solution of
        # expand_game, which the fused kernel does not build.)
        sol, res, mu = expand_and_solve(game, xbar, ubar, mu, settings, workspace)
        Pa = None if plan is None else torch.cat([sol.P, sol.a.unsqueeze(-1)], dim=-1)
        P, a = (sol.P, sol.a) if Pa is None else (Pa[..., :-1], Pa[..., -1])
        state = _Iterate(xbar, ubar, P, a, sol.Z, sol.zeta, sol.own_hessian, res, mu, Pa)
        l2_first = l2_merit(sol, res)
    if settings.merit == "l2":  # decisions on the l2 merit, convergence on the max
        state.conv, state.res = state.res, l2_first
    failed = ~torch.isfinite(state.res)
    iterations = torch.ones(b, dtype=torch.long, device=x0.device)
    stalled = torch.zeros(b, dtype=torch.bool, device=x0.device)
    forced = torch.zeros(b, dtype=torch.long, device=x0.device)
    damped = torch.zeros(b, dtype=torch.bool, device=x0.device)  # last step was < 1
    # Residual ratios of the last two full steps (0: not a full step).
    ratio = x0.new_zeros(b)
    ratio_prev = x0.new_zeros(b)

    worse = torch.zeros(b, dtype=torch.long, device=x0.device)  # iterations in a row
    for k in range(settings.max_iterations - 1):
        conv = state.res if state.conv is None else state.conv
        active = (conv >= settings.tolerance) & ~failed & ~stalled
        idx = torch.nonzero(active).flatten()
        if idx.numel() == 0:
            break
        before_all = state.res.clone()
        K = settings.max_step_halvings
        # A forced step is the best of the short steps 2^-F .. 2^-K (a small move away
        # from the stall), whichever path below tries them.
        F = min(_FORCED_FROM, K)
        # Extrapolation first, whichever path below the other games take (so a game's
        # solve does not depend on its batch). No game has more than k + 1 iterations:
        # skip the test (and its sync) before.
        late = extrapolates and k + 1 >= after
        steady = (_steady(ratio[idx], ratio_prev[idx], iterations[idx], rate, after)
                  if late else None)
        if steady is not None and bool(steady.any()):
            # Steady linear convergence at rate r: the step 1/(1-r) removes the slow
            # mode's error at once; without progress these games take a full step below.
            sidx = idx[steady]
            r = ratio[sidx]
            longest = (1.0 / (1.0 - r)).clamp(max=settings.max_extrapolation)
            alpha = torch.stack([longest, 0.5 * (1.0 + longest)], dim=1).flatten()
            # Taken only if it beats what a full step would likely give (r times).
            missed, _, _ = _line_search_round(
                game, x0, sidx.repeat_interleave(2), alpha, state, settings, group=2,
                workspace=workspace, bar=(r * state.res[sidx]).repeat_interleave(2),
                plan=plan,
            )
            took = torch.ones(b, dtype=torch.bool, device=x0.device)
            took[missed] = False
            took_idx = sidx[took[sidx]]
            iterations[took_idx] += 1
            ratio[took_idx] = 0.0  # two full steps re-measure the rate
            ratio_prev[took_idx] = 0.0
            damped[took_idx] = False
            keep = torch.ones(b, dtype=torch.bool, device=x0.device)
            keep[took_idx] = False
            idx = idx[keep[idx]]
            if idx.numel() == 0:
                continue
        if bool(damped[idx].any()) and idx.numel() * (K + 1) <= _FEW_CANDIDATES:
            # Few games left, some of which needed a shorter step last time: every step
            # 1, 2^-1, .., 2^-K in one call (two calls cost twice one call's fixed cost).
            G = K + 1
            rep = idx.repeat_interleave(G)
            scale = 0.5 ** torch.arange(0, K + 1, dtype=x0.dtype, device=x0.device)
            may_force = forced[idx] < settings.max_forced_steps
            rejected, pick, attempted = _line_search_round(
                game, x0, rep, scale.repeat(idx.numel()), state, settings, group=G,
                force=may_force if K > 0 else None, workspace=workspace, force_from=F,
                bold=_watchdog(worse[idx], settings), plan=plan,
            )
            iterations[idx] += 1
            # The rate a full step achieved, as the full-step path below records it (so a
            # game's extrapolation does not depend on which path its batch took).
            ratio_prev[idx] = ratio[idx]
            full_step = (pick == 0) & ~attempted  # (a watchdog step may be the full one)
            ratio[idx] = torch.where(full_step, state.res[idx] / before_all[idx], 0.0)
            forced[idx] += attempted.long()
            damped[idx] = ~full_step
            stalled[rejected] = True
            worse[idx] = torch.where(state.res[idx] >= before_all[idx], worse[idx] + 1, 0)
            continue
        # Full steps for every active game first. (The bookkeeping of every game at
        # once on views, not gathers: a single game's solve is mostly bookkeeping.)
        sel = slice(None) if idx.numel() == b else idx
        full = x0.new_ones(idx.numel())
        before = state.res[sel].clone()
        rejected, _, _ = _line_search_round(
            game, x0, idx, full, state, settings, workspace=workspace, plan=plan
        )
        iterations[sel] += 1
        damped[sel] = False
        ratio_prev[sel] = ratio[sel]
        ratio[sel] = state.res[sel] / before
        if rejected.numel():
            damped[rejected] = True
            ratio[rejected] = 0.0
        # Rejected games try the shorter steps 2^-k, k = 1..K, keeping the longest that
        # makes progress: all in one batched call when they are few (a call's fixed cost
        # dominates), else k = 1..F-1 first (where nearly all accepted steps lie), then
        # F..K. Every path gives a game the same decision (the first step that makes
        # progress; else a forced attempt at the best of 2^-F..2^-K, counted once), so a
        # game's solve does not depend on which games share its batch.
        few = rejected.numel() * K <= _FEW_CANDIDATES
        for lo, hi in ((1, K),) if few or F <= 1 else ((1, F - 1), (F, K)):
            if rejected.numel() == 0 or hi < lo:
                continue
            scale = 0.5 ** torch.arange(lo, hi + 1, dtype=x0.dtype, device=x0.device)
            force = (forced[rejected] < settings.max_forced_steps) if hi == K else None
            # A watchdog step may be the full step: the forcing round tries it again
            # (the same numbers, rejected again unless forced) so that every path offers
            # a watchdog step the same candidates.
            again = int(force is not None and bool(settings.watchdog_after))
            if again:
                scale = torch.cat([scale.new_ones(1), scale])
            G = scale.numel()
            rep = rejected.repeat_interleave(G)
            alpha = scale.repeat(rejected.numel())
            still, _, attempted = _line_search_round(
                game, x0, rep, alpha, state, settings, group=G, force=force, workspace=workspace,
                force_from=max(F - lo, 0) + again,
                bold=None if force is None else _watchdog(worse[rejected], settings),
                plan=plan,
            )
            forced[rejected] += attempted.long()
            rejected = still
        if rejected.numel():
            stalled[rejected] = True
        worse[sel] = torch.where(state.res[sel] >= before_all[sel], worse[sel] + 1, 0)

    xbar, ubar, P = state.x, state.u, state.P
    res = state.res if state.conv is None else state.conv
    Z, zeta = state.Z, state.zeta
    cov = ece_covariance(state.own, settings.temperature)
    converged = res < settings.tolerance
    # A game that failed at its very first iterate has no good one: keep its numbers
    # finite (zero gains and offsets) instead of 0 * inf = NaN.
    xsafe = torch.where(failed[:, None, None], torch.zeros_like(xbar), xbar)
    offsets = -(ubar + (P @ xsafe[:, :-1].unsqueeze(-1)).squeeze(-1))
    offsets = torch.where(failed[:, None, None], torch.zeros_like(offsets), offsets)
    return GameSolution(
        states=xbar,
        controls=ubar,
        gains=P,
        offsets=offsets,
        covariances=cov,
        value_matrices=Z[:, 0],
        value_vectors=zeta[:, 0],
        costs=torch.where(
            failed[:, None],
            torch.full_like(costs_ := total_costs(game, xbar, ubar) if plan is None
                            else plan.total_costs(xbar, ubar), float("inf")),
            costs_,
        ),
        converged=converged,
        iterations=iterations,
        residual=res,
        failed=failed,
        temperature=settings.temperature,
    )
