"""The iterative solver's candidate evaluation in one compiled call (numba), and its
adaptor :class:`FusedPlan`.

Each line-search candidate of :func:`madg.solve.ilq.solve_game` is a closed-loop
rollout, the LQ expansion along it (the dynamics' Jacobians and every agent's cost
derivatives), the LQ game's backward pass and its residual. Done as separate kernel
calls, the fixed per-call cost (argument typing, torch <-> numpy views, descriptions
rebuilt, finiteness checks, a stage buffer of T (N D^2) entries per game written and
read back) is about half of one game's time. :func:`_evaluate_py` does all of it in one
call for games of built-in models and features: per block of candidates, side by side,
the rollouts, then backward in time, at each step, the Jacobians and the expansion of
that step straight into the LQ pass's own (N, D, D, lanes) work array and the pass's
step (:func:`madg.solve.kernels.lq_step.lq_step`): no stage storage at all. The
arithmetic is that of the separate kernels, operation for operation, so the numbers are
the same (tested bitwise against the separate path).

numba's cache keys a kernel on its own source file only: after editing
:mod:`.lq_step` or :mod:`.features`, clear the kernels' cache
(``src/madg/solve/kernels/__pycache__/*.nbi``) so this kernel is compiled again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from madg.solve.kernels.dynamics import DOUBLE_INTEGRATOR, builtin_dynamics, step_agents
from madg.solve.kernels.features import (
    add_game_features,
    compiled_total_costs,
    describe_costs,
    feature_work,
)
from madg.solve.kernels.lq_pass import LANES, sparse_columns
from madg.solve.kernels.lq_step import (
    ONE_LANE,
    ONE_LANE_MAX,
    lq_step,
    lq_step_one_lane,
    one_lane_copy,
    step_workspace,
    store_values,
    zero,
)
from madg.solve.kernels.runtime import parallel_kernel, serves, thread_count
from madg.solve.shift import raised_shift


@numba.njit(cache=True, nogil=True, inline="always")
def _block_features(Qf: np.ndarray, xs: np.ndarray, us: np.ndarray, index: np.ndarray,
                    b0: int, t: int, last: bool, costs: tuple[np.ndarray, ...],
                    convexify: bool,
                    work: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                    L: int) -> None:
    """Qf (N, D, D, L) <- the step-t expansion (the terminal one if ``last``) of the
    candidates b0 .. b0 + L - 1, lane by lane (:func:`.features.add_game_features`)."""
    zero(Qf)
    for l in range(L):
        q = b0 + l
        add_game_features(xs[q], us[q], t, last, costs, index[q], convexify, Qf, l, work)


def _evaluate_py(
    x0: np.ndarray,
    xbar: np.ndarray,
    ubar: np.ndarray,
    Pa: np.ndarray,
    index: np.ndarray,
    alpha: np.ndarray,
    mu: np.ndarray,
    models: np.ndarray,
    dts: np.ndarray,
    x_start: np.ndarray,
    u_start: np.ndarray,
    costs: tuple[np.ndarray, ...],
    convexify: bool,
    c_ptr: np.ndarray,
    c_idx: np.ndarray,
    a_ptr: np.ndarray,
    a_row: np.ndarray,
    b_ptr: np.ndarray,
    b_row: np.ndarray,
    owner: np.ndarray,
    ctrl_start: np.ndarray,
    control_floor: float,
    divergence: float,
    lanes: int,
    xs: np.ndarray,
    us: np.ndarray,
    sol: np.ndarray,
    own: np.ndarray,
    V0: np.ndarray,
    res: np.ndarray,
    ss: np.ndarray,
    ok: np.ndarray,
    bad: np.ndarray,
) -> None:
    """Evaluate K candidates: candidate q rolls out u_t = u_bar_t - P_t (x_t - x_bar_t)
    - alpha_q a_t of game g = index[q] from x0[g], expands the game along it (state
    Hessians shifted by mu_q), solves the LQ game and measures its residual.

    Args:
        x0: (G, n); xbar: (G, T+1, n), ubar: (G, T, M) nominals; Pa: (G, T, M, n+1)
            their [P | a] (G games in all).
        index, alpha, mu: (K,) each candidate's game, step size and shift.
        models .. u_start: :func:`madg.solve.kernels.dynamics.builtin_dynamics`.
        costs: :func:`madg.solve.kernels.features.describe_costs`'s description of the
            G games' costs; convexify: project the pairs' Hessians.
        c_ptr, c_idx: agent i's stage entries the expansion writes (flat r * D + c).
        a_ptr .. b_row: the entries of A and B that can be nonzero (sparse columns).
        owner, ctrl_start: the controls' agents (:func:`.lq_pass._lq_backward_py`).
        control_floor: added to each agent's own-control diagonal; divergence: a
            rollout with |x| above it is bad.
        lanes: candidates per block.
        xs: out (K, T+1, n); us: out (K, T, M); sol: out (K, T, M, n+1) [P | a];
        own: out, zero on entry, (K, T, M, M) S^ii; V0: out (1, K, n+1, N, n+1) the
        values at step 0; res: out (K,) max_t |y_t| (NaN if any y is); ss: out (K,)
        sum_t ||y_t||^2; ok: out (K,)
        whether the LQ game was well-posed; bad: out (K,) a rollout not finite or
        diverged, or an expansion not finite.
    """
    K = index.shape[0]
    T, M = ubar.shape[1], ubar.shape[2]
    n = x0.shape[1]
    N = models.shape[0]
    n1 = n + 1
    D = n1 + M
    L = 1 if ONE_LANE else min(lanes, K)
    nblocks = (K + L - 1) // L
    for blk in numba.prange(nblocks):
        b0 = min(blk * L, K - L)  # the last block overlaps the one before (same results)
        V, VW, Qf, Sw, X, QK, Ab, Bb, piv_ok, Sl, Lc = step_workspace(N, n, M, L)
        Yo = np.empty((L, M))
        okb = np.empty(L, dtype=np.bool_)
        fin = np.zeros(L)
        rmax = np.zeros(L)
        rss = np.zeros(L)
        x = np.empty(n)
        work = feature_work()
        # Rollouts (as :func:`.rollout._rollout_feedback_py`).
        for l in range(L):
            q = b0 + l
            g = index[q]
            al = alpha[q]
            okb[l] = True
            broke = False
            for k in range(n):
                x[k] = x0[g, k]
                xs[q, 0, k] = x[k]
            for t in range(T):
                for j in range(M):
                    s = ubar[g, t, j] - al * Pa[g, t, j, n]
                    for k in range(n):
                        s -= Pa[g, t, j, k] * (x[k] - xbar[g, t, k])
                    us[q, t, j] = s
                    if not np.isfinite(s):
                        broke = True
                step_agents(x, us[q, t], models, dts, x_start, u_start)
                for k in range(n):
                    xs[q, t + 1, k] = x[k]
            for t in range(T + 1):
                for k in range(n):
                    v = xs[q, t, k]
                    if not (np.isfinite(v) and abs(v) <= divergence):
                        broke = True
            bad[q] = broke
        # Terminal values V~ = [[Q_T + mu I, l_T], [l_T', 0]].
        # (the flags as runtime values, t == T: literal True / False would each compile
        # the features once more, ~1.5-3 s a build)
        _block_features(Qf, xs, us, index, b0, T, T == T, costs, convexify, work, L)
        for i in range(N):
            for r in range(n1):
                for c in range(n1):
                    for l in range(L):
                        V[i, r, c, l] = Qf[i, r, c, l] if (r < n or c < n) else 0.0
                        fin[l] += Qf[i, r, c, l] * 0.0
            for r in range(n):
                for l in range(L):
                    if mu[b0 + l] != 0.0:
                        V[i, r, r, l] += mu[b0 + l]
        for t in range(T - 1, -1, -1):
            # The step's Jacobians (as :func:`.dynamics._linearize_builtin_py`; the
            # entries not set here stay zero).
            for l in range(L):
                q = b0 + l
                s = 0.0
                for i in range(N):
                    o, c, dt = x_start[i], u_start[i], dts[i]
                    for k in range(4):
                        Ab[o + k, o + k, l] = 1.0
                    if models[i] == DOUBLE_INTEGRATOR:
                        Ab[o, o + 2, l] = dt
                        Ab[o + 1, o + 3, l] = dt
                    else:
                        v, th = xs[q, t, o + 2], xs[q, t, o + 3]
                        co, si = np.cos(th) * dt, np.sin(th) * dt
                        Ab[o, o + 2, l] = co
                        Ab[o, o + 3, l] = -v * si
                        Ab[o + 1, o + 2, l] = si
                        Ab[o + 1, o + 3, l] = v * co
                        s += (co + v * si) * 0.0
                    Bb[o + 2, c, l] = dt
                    Bb[o + 3, c + 1, l] = dt
                fin[l] += s
            # The step's stage costs, straight into the pass's work array.
            _block_features(Qf, xs, us, index, b0, t, t == T, costs, convexify, work, L)
            for i in range(N):
                for e in range(c_ptr[i], c_ptr[i + 1]):
                    r = c_idx[e] // D
                    c = c_idx[e] - r * D
                    for l in range(L):
                        fin[l] += Qf[i, r, c, l] * 0.0
                if control_floor > 0:
                    for k in range(n1 + ctrl_start[i], n1 + ctrl_start[i + 1]):
                        for l in range(L):
                            Qf[i, k, k, l] += control_floor
                for r in range(n):
                    for l in range(L):
                        if mu[b0 + l] != 0.0:
                            Qf[i, r, r, l] += mu[b0 + l]
            lq_step(Qf, V, VW, Ab, Bb, Sw, X, QK, piv_ok, Sl, Lc, a_ptr, a_row, b_ptr, b_row,
                    owner, ctrl_start, okb, Yo, own[b0 : b0 + L, t], sol[b0 : b0 + L, t])
            for l in range(L):
                for j in range(M):
                    y = abs(Yo[l, j])
                    rss[l] += Yo[l, j] * Yo[l, j]
                    r0 = rmax[l]
                    if r0 == r0 and not y <= r0:  # a NaN y sets NaN, which sticks
                        rmax[l] = y
        store_values(V0[0, b0 : b0 + L], V, L)
        for l in range(L):
            q = b0 + l
            res[q] = rmax[l]
            ss[q] = rss[l]
            ok[q] = okb[l]
            if fin[l] != 0.0:  # NaN too
                bad[q] = True


evaluate_candidates = parallel_kernel(_evaluate_py)
evaluate_one_lane = parallel_kernel(one_lane_copy(_evaluate_py, lq_step=lq_step_one_lane))
"""The candidate evaluation in blocks of one candidate (:data:`.lq_step.ONE_LANE`): for
calls of at most :data:`ONE_LANE_CANDIDATES` candidates, where blocks of games side by
side have too few games to vectorize."""

ONE_LANE_CANDIDATES = ONE_LANE_MAX
"""Calls of this many candidates or fewer take :data:`evaluate_one_lane` (serial); more
take blocks of games side by side. Measured on crossing games, one thread: a game alone
solves in 0.7x the time, and from three candidates a call is faster in blocks
(BENCHMARKS.md, fourteenth session)."""


@dataclass(frozen=True)
class Candidates:
    """The evaluated candidates of one call (K of them): what the solver keeps of an
    accepted one. ``P``, ``a`` are views of ``Pa``; ``Z``, ``zeta`` (K, 1, N, n, n),
    (K, 1, N, n) views of the step-0 values; ``residual`` (max_t ||y_t||_inf) and
    ``residual_l2`` (sqrt(sum_t ||y_t||^2)) are inf where the rollout or expansion was
    bad or the LQ game stayed ill-posed; ``mu`` the shifts used."""

    x: Tensor
    u: Tensor
    Pa: Tensor
    own_hessian: Tensor
    V0: Tensor
    residual: Tensor
    residual_l2: Tensor
    mu: Tensor

    @property
    def P(self) -> Tensor:
        return self.Pa[..., :-1]

    @property
    def a(self) -> Tensor:
        return self.Pa[..., -1]

    @property
    def Z(self) -> Tensor:
        n = self.Pa.shape[-1] - 1
        return self.V0.permute(1, 0, 3, 2, 4)[..., :n, :n]

    @property
    def zeta(self) -> Tensor:
        n = self.Pa.shape[-1] - 1
        return self.V0.permute(1, 0, 3, 2, 4)[..., :n, n]


class FusedPlan:
    """What :func:`evaluate_candidates` needs of one solve's games, built once per solve
    (:meth:`build`): the models, the costs' description and the sparsity patterns."""

    def __init__(self, game: Any, x0: Tensor, models: tuple[np.ndarray, ...],
                 described: tuple[tuple[np.ndarray, ...], np.ndarray], convexify: bool,
                 control_floor: float, divergence: float, max_increases: int) -> None:
        self.x0 = x0.contiguous()
        self.models = models
        self.costs, pattern = described
        n, N, M = x0.shape[1], game.num_agents, game.control_dim
        self.shape = (game.horizon, n, N, M)
        c_ptr = np.zeros(N + 1, dtype=np.int64)
        c_ptr[1:] = np.cumsum(pattern.reshape(N, -1).sum(1))
        self.c_ptr = c_ptr
        self.c_idx = np.nonzero(pattern.reshape(N, -1))[1].astype(np.int64)
        a_pat, b_pat = np.zeros((n, n), dtype=bool), np.zeros((n, M), dtype=bool)
        for agent, xs, us in zip(game.agents, game.state_slices, game.control_slices,
                                 strict=True):
            pa, pb = agent.dynamics.jacobian_pattern()
            a_pat[xs, xs] = pa
            b_pat[xs, us] = pb
        self.dyn = (*sparse_columns(a_pat), *sparse_columns(b_pat))
        dims = game.control_dims
        self.owner = np.repeat(np.arange(N, dtype=np.int64), dims)
        self.ctrl_start = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
        self.convexify = convexify
        self.control_floor = float(control_floor)
        self.divergence = float(divergence)
        self.max_increases = max_increases

    @staticmethod
    def build(game: Any, x0: Tensor, convexify: bool, control_floor: float,
              divergence: float, max_increases: int) -> FusedPlan | None:
        """The plan of a solve of ``game`` from x0 (B, n); None where the fused kernel does
        not serve (tensors that are not float64 CPU outside autograd, a model or cost the
        kernels do not know, agents that are not 4 states and 2 controls, or a local
        feature with a negative weight)."""
        if not serves(x0):
            return None
        models = builtin_dynamics(game)
        if models is None or any(
            (a.dynamics.state_dim, a.dynamics.control_dim) != (4, 2) for a in game.agents
        ):
            return None
        shape = (x0.shape[0], game.horizon + 1, x0.shape[1])  # only its shape is read
        described = describe_costs(game, x0.new_empty(1, 1, 1).expand(*shape))
        if described is None:
            return None
        return FusedPlan(game, x0, models, described, convexify, control_floor, divergence,
                         max_increases)

    def total_costs(self, x: Tensor, u: Tensor) -> Tensor:
        """Each agent's total cost (B, N) along x (B, T+1, n), u (B, T, M) of the plan's
        games: :func:`madg.solve.solution.total_costs`, compiled."""
        out = x.new_empty(x.shape[0], self.shape[2])
        compiled_total_costs(x.contiguous().numpy(), u.contiguous().numpy(), self.costs,
                             out.numpy(), threads=thread_count())
        return out

    def _call(self, xbar: Tensor, ubar: Tensor, Pa: Tensor, index: Tensor, alpha: Tensor,
              mu: Tensor) -> tuple[Tensor, ...]:
        T, n, N, M = self.shape
        K = index.shape[0]
        x0 = self.x0
        xs, us = x0.new_empty(K, T + 1, n), x0.new_empty(K, T, M)
        sol, own = x0.new_empty(K, T, M, n + 1), x0.new_zeros(K, T, M, M)
        V0 = x0.new_empty(1, K, n + 1, N, n + 1)
        res, ss = x0.new_empty(K), x0.new_empty(K)
        ok = torch.empty(K, dtype=torch.bool)
        bad = torch.empty(K, dtype=torch.bool)
        threads = thread_count()
        # Fewer candidates than full blocks for every thread, three or more agents: one
        # narrower block a thread (a lane's numbers do not depend on its block's width).
        # 4 agents, 500 games, 2 threads: 11 % faster; 2 agents: 5 % slower, so not there.
        lanes = LANES if threads <= 1 or N < 3 else min(LANES, max(1, -(-K // threads)))
        kernel = evaluate_candidates
        if K <= ONE_LANE_CANDIDATES:
            kernel, threads = evaluate_one_lane, 1
        kernel(
            x0.numpy(), xbar.numpy(), ubar.numpy(), Pa.numpy(),
            index.numpy(), alpha.contiguous().numpy(), mu.contiguous().numpy(),
            *self.models, self.costs, self.convexify, self.c_ptr, self.c_idx, *self.dyn,
            self.owner, self.ctrl_start, self.control_floor, self.divergence, lanes,
            xs.numpy(), us.numpy(), sol.numpy(), own.numpy(), V0.numpy(), res.numpy(),
            ss.numpy(), ok.numpy(), bad.numpy(),
            threads=threads,
        )
        return xs, us, sol, own, V0, res, ss, ok, bad

    def evaluate(self, xbar: Tensor, ubar: Tensor, Pa: Tensor, index: Tensor, alpha: Tensor,
                 mu: Tensor) -> Candidates:
        """The candidates (index, alpha, mu) (K,) of the nominals (xbar, ubar, Pa) of every
        game (:func:`_evaluate_py`), with the regularization of
        :func:`madg.solve.regularize.solve_regularized`: a candidate whose LQ game is
        ill-posed is evaluated again with mu * 10 (from 1e-3), up to ``max_increases``
        times. The solver's first iterate is such a call too: the step 0 and the nominal's
        gains (zero, or a warm start's) roll out the nominal's controls."""
        index = index.to(torch.int64)
        xs, us, sol, own, V0, res, ss, ok, bad = self._call(xbar, ubar, Pa, index, alpha, mu)
        # The bookkeeping on numpy views (a torch call costs several times a numpy one).
        okn, badn = ok.numpy(), bad.numpy()
        for r in range(self.max_increases):
            redo_n = np.flatnonzero(~okn & ~badn)
            if redo_n.size == 0:
                break
            if r == 0:
                mu = mu.clone()
            redo = torch.from_numpy(redo_n)
            mu[redo] = raised_shift(mu[redo])
            sub = self._call(xbar, ubar, Pa, index[redo], alpha[redo], mu[redo])
            for full, part in zip((xs, us, sol, own), sub[:4], strict=True):
                full[redo] = part
            V0[:, redo] = sub[4]
            for full, part in zip((res, ss, ok, bad), sub[5:], strict=True):
                full[redo] = part
        l2 = ss.sqrt_()
        reject = badn | ~okn
        if reject.any():
            res.numpy()[reject] = np.inf
            l2.numpy()[reject] = np.inf
        return Candidates(xs, us, sol, own, V0, res, l2, mu)
