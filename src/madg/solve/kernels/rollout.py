"""Closed-loop rollouts of the built-in dynamics, compiled, and their adaptor
:func:`rollout` (one rollout per candidate step size of the line search)."""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from madg.solve.kernels.dynamics import builtin_dynamics, step_agents
from madg.solve.kernels.runtime import parallel_kernel, serves, thread_count


def _rollout_feedback_py(
    x0: np.ndarray,
    xbar: np.ndarray,
    ubar: np.ndarray,
    P: np.ndarray,
    a: np.ndarray,
    alpha: np.ndarray,
    index: np.ndarray,
    models: np.ndarray,
    dts: np.ndarray,
    x_start: np.ndarray,
    u_start: np.ndarray,
    xs: np.ndarray,
    us: np.ndarray,
) -> None:
    """Closed-loop rollouts u_t = u_bar_t - P_t (x_t - x_bar_t) - alpha a_t of agents
    with built-in dynamics, for the games ``index`` of the nominal arrays.

    Args:
        x0: (G, n) initial states; xbar: (G, T+1, n), ubar: (G, T, M) nominals;
            P: (G, T, M, n) gains; a: (G, T, M) offsets (G games in all).
        alpha: (K,) step sizes; index: (K,) the game of each rollout.
        models: (N,) each agent's model code (``DOUBLE_INTEGRATOR`` or ``UNICYCLE``).
        dts: (N,) their time steps; x_start, u_start: (N,) their first state and
            control coordinates (4 states and 2 controls each).
        xs: out (K, T+1, n) states; us: out (K, T, M) controls.
    """
    K = index.shape[0]
    T, M = ubar.shape[1], ubar.shape[2]
    n = x0.shape[1]
    for q in numba.prange(K):
        g = index[q]
        al = alpha[q]
        x = np.empty(n)
        for k in range(n):
            x[k] = x0[g, k]
            xs[q, 0, k] = x[k]
        for t in range(T):
            for j in range(M):
                s = ubar[g, t, j] - al * a[g, t, j]
                for k in range(n):
                    s -= P[g, t, j, k] * (x[k] - xbar[g, t, k])
                us[q, t, j] = s
            step_agents(x, us[q, t], models, dts, x_start, u_start)
            for k in range(n):
                xs[q, t + 1, k] = x[k]


rollout_feedback = parallel_kernel(_rollout_feedback_py)


def rollout(
    game: Any,
    x0: Tensor,
    xbar: Tensor,
    ubar: Tensor,
    P: Tensor,
    a: Tensor,
    alpha: Tensor,
    index: Tensor | None,
) -> tuple[Tensor, Tensor] | None:
    """:func:`madg.solve.ilq.rollout` in the compiled kernel: states (K, T+1, n) and
    controls (K, T, M); None where the kernel does not serve (an agent's model unknown
    to the kernels, or tensors that are not float64 CPU tensors outside autograd)."""
    if not serves(x0, xbar, ubar, P, a, alpha):
        return None
    models = builtin_dynamics(game)
    if models is None:
        return None
    K, T, M = alpha.shape[0], ubar.shape[1], ubar.shape[2]
    if index is None:
        index = torch.arange(K)
    xs = x0.new_empty(K, T + 1, x0.shape[-1])
    us = x0.new_empty(K, T, M)
    rollout_feedback(
        # Views as they are (the gains are views of the LQ solution's [P | a]): the
        # kernel reads strided arrays, a copy would cost more than the rollout.
        x0.numpy(),
        xbar.numpy(),
        ubar.numpy(),
        P.numpy(),
        a.numpy(),
        alpha.contiguous().numpy(),
        index.to(torch.int64).numpy(),
        *models,
        xs.numpy(),
        us.numpy(),
        threads=thread_count(),
    )
    return xs, us
