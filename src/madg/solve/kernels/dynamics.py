"""The built-in dynamics, compiled: the kernels' description of a game's models, the
linearization of the joint dynamics (:func:`linearize`) and the scan of A and B for
non-finite games and structural zeros (:func:`scan_dynamics`).

What a kernel needs to know about a model is declared by the model's class
(:mod:`madg.game.dynamics`): ``kernel_code`` (which closed form the kernels use) and
``jacobian_pattern()`` (the entries of its Jacobians that can be nonzero).
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from madg.game.dynamics import DoubleIntegrator, Unicycle
from madg.solve.kernels.runtime import parallel_kernel, serves, thread_count

DOUBLE_INTEGRATOR, UNICYCLE = DoubleIntegrator.kernel_code, Unicycle.kernel_code
"""Model codes of the kernels (the built-in dynamics, forward Euler)."""


@numba.njit(cache=True, nogil=True)
def step_agents(x: np.ndarray, u: np.ndarray, models: np.ndarray, dts: np.ndarray,
                x_start: np.ndarray, u_start: np.ndarray) -> None:
    """One forward-Euler step of every agent's built-in model, in place: the joint state
    x (n,) under the joint control u (M,); each agent has 4 states and 2 controls from
    ``x_start`` / ``u_start`` (the rollouts of :mod:`.rollout` and :mod:`.fused`)."""
    for i in range(models.shape[0]):
        o, c, dt = x_start[i], u_start[i], dts[i]
        a0, a1 = u[c], u[c + 1]
        if models[i] == DOUBLE_INTEGRATOR:
            x[o] += dt * x[o + 2]
            x[o + 1] += dt * x[o + 3]
            x[o + 2] += dt * a0
            x[o + 3] += dt * a1
        else:
            v, th = x[o + 2], x[o + 3]
            x[o] += dt * (v * np.cos(th))
            x[o + 1] += dt * (v * np.sin(th))
            x[o + 2] += dt * a0
            x[o + 3] += dt * a1


def builtin_dynamics(game: Any) -> tuple[np.ndarray, ...] | None:
    """The kernels' description of a game whose agents all have models the kernels know
    (a class that declares ``kernel_code`` itself: a subclass, which may change the
    model, does not inherit it): model codes, time steps, first state and first control
    coordinate per agent (int64/float64 arrays (N,)); None otherwise."""
    models = [vars(type(a.dynamics)).get("kernel_code") for a in game.agents]
    if any(m is None for m in models):
        return None
    return (
        np.asarray(models, dtype=np.int64),
        np.asarray([a.dynamics.dt for a in game.agents], dtype=np.float64),
        np.asarray([s.start for s in game.state_slices], dtype=np.int64),
        np.asarray([s.start for s in game.control_slices], dtype=np.int64),
    )


def _linearize_builtin_py(
    X: np.ndarray,
    models: np.ndarray,
    dts: np.ndarray,
    x_start: np.ndarray,
    u_start: np.ndarray,
    A: np.ndarray,
    Bm: np.ndarray,
) -> np.ndarray:
    """Jacobians of the joint dynamics of agents with built-in models (every entry of
    A (T, B, n, n) and Bm (T, B, n, M) written, time-major) at the states X (B, T+1, n)
    (the last is not used); returns (B,) whether each game's are finite."""
    T, Bsz, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    N = models.shape[0]
    acc = np.zeros((T, Bsz))
    for t in numba.prange(T):
        for b in range(Bsz):
            At = A[t, b]
            Bt = Bm[t, b]
            for r in range(n):
                for c in range(n):
                    At[r, c] = 0.0
                for c in range(M):
                    Bt[r, c] = 0.0
            s = 0.0
            for i in range(N):
                o, c, dt = x_start[i], u_start[i], dts[i]
                for k in range(4):
                    At[o + k, o + k] = 1.0
                if models[i] == DOUBLE_INTEGRATOR:
                    At[o, o + 2] = dt
                    At[o + 1, o + 3] = dt
                else:
                    v, th = X[b, t, o + 2], X[b, t, o + 3]
                    co, si = np.cos(th) * dt, np.sin(th) * dt
                    At[o, o + 2] = co
                    At[o, o + 3] = -v * si
                    At[o + 1, o + 2] = si
                    At[o + 1, o + 3] = v * co
                    s += (co + v * si) * 0.0
                Bt[o + 2, c] = dt
                Bt[o + 3, c + 1] = dt
            acc[t, b] = s
    out = np.empty(Bsz, dtype=np.bool_)
    for b in range(Bsz):
        s = 0.0
        for t in range(T):
            s += acc[t, b]
        out[b] = s == 0.0
    return out


linearize_builtin = parallel_kernel(_linearize_builtin_py)


@numba.njit(cache=True, nogil=True)
def scan_time_major(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For matrices X (T, b, k) (time-major, k entries each): (b,) whether each game's
    are finite, and (k,) which entries are nonzero in some game and step."""
    T, b, k = X.shape
    acc = np.zeros(b)
    nz = np.zeros(k, dtype=np.bool_)
    for t in range(T):
        for l in range(b):
            s = 0.0
            for e in range(k):
                v = X[t, l, e]
                s += v * 0.0
                if v != 0.0:
                    nz[e] = True
            acc[l] += s
    return acc == 0.0, nz


SQUARED, SMOOTH_NORM, INVERSE_DISTANCE, COLLISION = 0, 1, 2, 3
"""Feature codes of :func:`expand_features` (the built-in feature costs)."""


def linearize(
    game: Any, x: Tensor
) -> tuple[Tensor, Tensor, Tensor, tuple[np.ndarray, np.ndarray]] | None:
    """:func:`madg.solve.expand.linearize_dynamics` at the states x (B, T+1, n) in the
    compiled kernel: A, B (batch-first views of time-major storage), (B,) whether each
    game's are finite, and the entries of A and B that can be nonzero. None where the
    kernel does not serve (x not a float64 CPU tensor outside autograd, or an agent's
    model unknown to the kernels; the built-in Jacobians do not depend on the control)."""
    if not serves(x):
        return None
    described = builtin_dynamics(game)
    if described is None:
        return None
    b, T1, n = x.shape
    M = game.control_dim
    A, Bm = x.new_empty(T1 - 1, b, n, n), x.new_empty(T1 - 1, b, n, M)
    a_pat, b_pat = np.zeros((n, n), dtype=bool), np.zeros((n, M), dtype=bool)
    for agent, xs, us in zip(game.agents, game.state_slices, game.control_slices, strict=True):
        pa, pb = agent.dynamics.jacobian_pattern()
        a_pat[xs, xs] = pa
        b_pat[xs, us] = pb
    finite = linearize_builtin(x.contiguous().numpy(), *described, A.numpy(), Bm.numpy(),
                               threads=thread_count())
    return A.transpose(0, 1), Bm.transpose(0, 1), torch.from_numpy(finite), (a_pat, b_pat)


def scan_dynamics(A: Tensor, Bm: Tensor) -> tuple[Tensor, tuple[np.ndarray, np.ndarray]] | None:
    """For A (B, T, n, n) and Bm (B, T, n, M), batch-first views of time-major storage:
    (B,) whether each game's are finite and the entries of A and of B nonzero in some
    game and step (which the LQ pass skips), in one pass; None where the kernels do not
    serve the tensors."""
    if not serves(A, Bm):
        return None
    b, T = A.shape[0], A.shape[1]
    finite = torch.ones(b, dtype=torch.bool)
    patterns = []
    for p in (A, Bm):
        pt = p.transpose(0, 1)
        fin, nz = scan_time_major(pt.reshape(T, b, -1).numpy())
        finite &= torch.from_numpy(fin)
        patterns.append(nz.reshape(pt.shape[-2:]))
    return finite, (patterns[0], patterns[1])
