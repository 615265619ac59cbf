"""Compiled CPU kernels of the solver (numba): the LQ game's backward pass, the
expansion of the built-in feature costs and dynamics, and closed-loop rollouts.

The torch backward pass (:func:`madg.solve.lq.solve_lq_game`) costs about 15 tensor
calls per time step; on the CPU, with matrices of 13 x 13, their fixed cost dominates
the arithmetic, and at a large batch the batched products run far below the core's
speed. :func:`lq_backward` does the same recursion in compiled loops: games in blocks
of :data:`LANES` side by side, innermost, so that every multiply-add runs over a
contiguous run of games (SIMD); the products read only the stage entries the
expansion wrote and the entries of A and B that can be nonzero (the joint dynamics are
block-diagonal over agents, and each agent's Jacobians are sparse).

Per game and step, with W~ = [[A, 0, B], [0, 1, 0]] and V~^i agent i's homogeneous
value (see :func:`madg.solve.lq.solve_lq_game`):

    Qf~^i = C~^i + W~'V~^i W~,    S [P | a] = [Y | y] (agent i's control rows of Qf~^i),
    V~^i <- K~'Qf~^i K~,  K~ = [[I], [-P, -a]].

The coupled systems of a block are solved together by Gaussian elimination without
pivoting; a game whose pivot is small against its row (|d| <= 1e-3 max) is redone with
partial pivoting, where an exactly zero pivot flags the game (as
``torch.linalg.solve_ex`` does). The kernels serve float64 CPU tensors outside
autograd (``MADG_NO_KERNEL=1`` turns them off); the torch code serves every other
case (CUDA, gradients, float32, user-supplied costs and dynamics) and is the reference
the tests compare them with. numba compiles each kernel on first use and caches it
beside this file (docs/solver.md).
"""

from __future__ import annotations

import os
import threading
import types
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
import torch

# numba's own thread pool: its OpenMP layer would share (and fight over) the OpenMP
# runtime torch has loaded.
if numba.config.THREADING_LAYER == "default":  # type: ignore[attr-defined]
    numba.config.THREADING_LAYER = "workqueue"  # type: ignore[attr-defined]

DOUBLE_INTEGRATOR, UNICYCLE = 0, 1
"""Model codes of the kernels (the built-in dynamics, forward Euler)."""

LANES = 64
"""Games processed side by side in the LQ pass, for every problem size. Long runs of
games beat a block that fits the cache: at 500 games, 4 agents took 540 ms a pass with
13 games a block (the block's work arrays within 256 KB) and 290 ms with 64; 8 agents
(100 games) 1590 ms with 4 and 700 ms with 64."""


_LOCK = threading.Lock()
"""numba's workqueue pool must not be entered from two threads at once."""


_THREADS = [1]
"""Threads the kernels use (set by :func:`set_threads`)."""


def _parallel_kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled twice (each on first use, cached beside this file): with its
    ``prange`` loops run on numba's thread pool when more than one thread is asked for,
    else as plain loops (the parallel build takes ~4x longer to compile: 19 s against
    ~5 s for the LQ pass). Both give the same numbers: no loop reduces across
    iterations. Called under :data:`_LOCK` (Python threads take turns)."""
    # A copy under another name for the serial build: numba's cache index does not key
    # on the parallel flag, so the two builds of one function would share cache entries.
    plain = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_serial",
                               fn.__defaults__, fn.__closure__)
    plain.__qualname__ = fn.__qualname__ + "_serial"
    serial = numba.njit(cache=True, nogil=True)(plain)
    parallel = numba.njit(cache=True, parallel=True, nogil=True)(fn)

    def call(*args: Any) -> Any:
        with _LOCK:
            if _THREADS[0] > 1:
                if numba.get_num_threads() != _THREADS[0]:
                    numba.set_num_threads(_THREADS[0])
                return parallel(*args)
            return serial(*args)

    call.__doc__ = fn.__doc__
    return call


def kernel_available() -> bool:
    """Whether the compiled kernels are used (they are unless ``MADG_NO_KERNEL=1``)."""
    return os.environ.get("MADG_NO_KERNEL", "") not in ("1", "true", "yes")


def serves(*tensors: Any) -> bool:
    """Whether the kernels serve these tensors (None entries skipped): all float64 on the
    CPU, none needing gradients, and the kernels not turned off."""
    ts = [t for t in tensors if t is not None]
    return (
        kernel_available()
        and all(t.device.type == "cpu" and t.dtype == torch.float64 for t in ts)
        and not (torch.is_grad_enabled() and any(t.requires_grad for t in ts))
    )


def builtin_dynamics(game: Any) -> tuple[np.ndarray, ...] | None:
    """The kernels' description of a game whose agents all have built-in models (exact
    types: a subclass may change the model): model codes, time steps, first state and
    first control coordinate per agent (int64/float64 arrays (N,)); None otherwise."""
    from madg.game.dynamics import DoubleIntegrator, Unicycle

    codes = {DoubleIntegrator: DOUBLE_INTEGRATOR, Unicycle: UNICYCLE}
    models = [codes.get(type(a.dynamics)) for a in game.agents]
    if any(m is None for m in models):
        return None
    return (
        np.asarray(models, dtype=np.int64),
        np.asarray([a.dynamics.dt for a in game.agents], dtype=np.float64),
        np.asarray([s.start for s in game.state_slices], dtype=np.int64),
        np.asarray([s.start for s in game.control_slices], dtype=np.int64),
    )


def _lq_backward_py(
    C: np.ndarray,
    A: np.ndarray,
    Bm: np.ndarray,
    VT: np.ndarray,
    owner: np.ndarray,
    a_ptr: np.ndarray,
    a_row: np.ndarray,
    b_ptr: np.ndarray,
    b_row: np.ndarray,
    c_ptr: np.ndarray,
    c_idx: np.ndarray,
    ctrl_start: np.ndarray,
    keep_values: bool,
    lanes: int,
    sol_all: np.ndarray,
    y_all: np.ndarray,
    own_all: np.ndarray,
    ok: np.ndarray,
    V_all: np.ndarray,
) -> None:
    """The backward pass (compiled by numba below).

    Args:
        C: (T, N, D, D, B) homogeneous stage matrices, games innermost.
        A: (T, B, n, n), Bm: (T, B, n, M) dynamics.
        VT: (B, n+1, N, n+1) terminal homogeneous values.
        owner: (M,) agent owning each control coordinate.
        a_ptr, a_row: the rows k of column c of A that are nonzero in some game and step
            are ``a_row[a_ptr[c]:a_ptr[c + 1]]`` (compressed sparse columns).
        b_ptr, b_row: likewise for Bm.
        c_ptr, c_idx: agent i's stage entries that may be nonzero, as flat indices
            r * D + c: ``c_idx[c_ptr[i]:c_ptr[i + 1]]`` (the others are not read).
        ctrl_start: (N + 1,) agent i's controls are ctrl_start[i]:ctrl_start[i + 1].
        keep_values: write every step's values to V_all (else only step 0's).
        lanes: games per block (:data:`LANES`).
        sol_all: out (B, T, M, n+1) [P | a]; y_all: out (B, T, M) y; own_all: out,
        zero on entry, (B, T, M, M) the symmetric own-control blocks S^ii; ok: out (B,)
        False where a coupled system was singular, an S^ii not positive definite or a
        gain not finite; V_all: out (Tv, B, n+1, N, n+1).
    """
    T, N, D = C.shape[0], C.shape[1], C.shape[2]
    Bsz = C.shape[4]
    n = A.shape[2]
    M = Bm.shape[3]
    n1 = n + 1
    L = min(lanes, Bsz)
    nblocks = (Bsz + L - 1) // L
    for blk in numba.prange(nblocks):
        b0 = min(blk * L, Bsz - L)  # the last block overlaps the one before (same results)
        V = np.empty((N, n1, n1, L))
        VW = np.empty((n1, D, L))
        Qf = np.empty((N, D, D, L))
        Sw = np.empty((M, D, L))
        X = np.empty((M, n1, L))
        QK = np.empty((D, n1, L))
        Ab = np.empty((n, n, L))
        Bb = np.empty((n, M, L))
        piv_ok = np.empty(L, dtype=np.bool_)
        Sl = np.empty((M, D))
        Lc = np.empty((M, M))
        for l in range(L):
            ok[b0 + l] = True
        # Views of this block's games (indices into them are provably non-negative,
        # which lets the compiler drop negative-index handling and vectorize).
        VTb = VT[b0 : b0 + L]
        for i in range(N):
            for r in range(n1):
                for c in range(n1):
                    for l in range(L):
                        V[i, r, c, l] = VTb[l, r, i, c]
        for t in range(T - 1, -1, -1):
            Cb = C[t, :, :, :, b0 : b0 + L]
            At_ = A[t, b0 : b0 + L]
            Bt_ = Bm[t, b0 : b0 + L]
            if keep_values and t == T - 1:
                Vo = V_all[T, b0 : b0 + L]
                for r in range(n1):
                    for i in range(N):
                        for c in range(n1):
                            for l in range(L):
                                Vo[l, r, i, c] = V[i, r, c, l]
            # The block's dynamics with games innermost (only the entries used).
            for c in range(n):
                for e in range(a_ptr[c], a_ptr[c + 1]):
                    k = a_row[e]
                    for l in range(L):
                        Ab[k, c, l] = At_[l, k, c]
            for j in range(M):
                for e in range(b_ptr[j], b_ptr[j + 1]):
                    k = b_row[e]
                    for l in range(L):
                        Bb[k, j, l] = Bt_[l, k, j]
            for i in range(N):
                # VW = V~ W~: x columns V A, the 1 column V's own, u columns V B.
                for r in range(n1):
                    for c in range(D):
                        for l in range(L):
                            VW[r, c, l] = 0.0
                    for l in range(L):
                        VW[r, n, l] = V[i, r, n, l]
                    for c in range(n):
                        for e in range(a_ptr[c], a_ptr[c + 1]):
                            k = a_row[e]
                            for l in range(L):
                                VW[r, c, l] += V[i, r, k, l] * Ab[k, c, l]
                    for j in range(M):
                        for e in range(b_ptr[j], b_ptr[j + 1]):
                            k = b_row[e]
                            for l in range(L):
                                VW[r, n1 + j, l] += V[i, r, k, l] * Bb[k, j, l]
                # Qf = C + W~' VW: x rows A' VW, the 1 row VW's, u rows B' VW.
                for r in range(D):
                    for c in range(D):
                        for l in range(L):
                            Qf[i, r, c, l] = 0.0
                for e in range(c_ptr[i], c_ptr[i + 1]):
                    r = c_idx[e] // D
                    c = c_idx[e] - r * D
                    for l in range(L):
                        Qf[i, r, c, l] = Cb[i, r, c, l]
                for c in range(D):
                    for l in range(L):
                        Qf[i, n, c, l] += VW[n, c, l]
                for r in range(n):
                    for e in range(a_ptr[r], a_ptr[r + 1]):
                        k = a_row[e]
                        for c in range(D):
                            for l in range(L):
                                Qf[i, r, c, l] += Ab[k, r, l] * VW[k, c, l]
                for j in range(M):
                    for e in range(b_ptr[j], b_ptr[j + 1]):
                        k = b_row[e]
                        for c in range(D):
                            for l in range(L):
                                Qf[i, n1 + j, c, l] += Bb[k, j, l] * VW[k, c, l]
            # The coupled systems S [P | a] = [Y | y] (agent i's control rows of Qf~^i):
            # elimination without pivoting across the block's games at once; a game
            # whose pivot is small against its row is redone with partial pivoting.
            Yo = y_all[b0 : b0 + L, t]
            Oo = own_all[b0 : b0 + L, t]
            for j in range(M):
                ow = owner[j]
                for c in range(D):
                    for l in range(L):
                        Sw[j, c, l] = Qf[ow, n1 + j, c, l]
                for l in range(L):
                    Yo[l, j] = Qf[ow, n1 + j, n, l]
                for j2 in range(ctrl_start[ow], ctrl_start[ow + 1]):
                    for l in range(L):
                        v = Qf[ow, n1 + j, n1 + j2, l] + Qf[ow, n1 + j2, n1 + j, l]
                        Oo[l, j, j2] = 0.5 * v
            for l in range(L):
                piv_ok[l] = True
            for p in range(M):
                for l in range(L):
                    d = Sw[p, n1 + p, l]
                    big = 0.0
                    for c in range(n1 + p, D):
                        big = max(big, abs(Sw[p, c, l]))
                    for q in range(p + 1, M):
                        big = max(big, abs(Sw[q, n1 + p, l]))
                    if not abs(d) > 1e-3 * big:
                        piv_ok[l] = False
                        Sw[p, n1 + p, l] = 1.0  # keeps this lane finite; it is redone
                for q in range(p + 1, M):
                    for l in range(L):
                        X[0, 0, l] = Sw[q, n1 + p, l] / Sw[p, n1 + p, l]
                    for c in range(D):
                        for l in range(L):
                            Sw[q, c, l] -= X[0, 0, l] * Sw[p, c, l]
            for p in range(M - 1, -1, -1):
                for c in range(n1):
                    for l in range(L):
                        QK[0, c, l] = Sw[p, c, l]
                    for q in range(p + 1, M):
                        for l in range(L):
                            QK[0, c, l] -= Sw[p, n1 + q, l] * X[q, c, l]
                    for l in range(L):
                        X[p, c, l] = QK[0, c, l] / Sw[p, n1 + p, l]
            for l in range(L):
                if piv_ok[l]:
                    continue
                for j in range(M):
                    for c in range(D):
                        Sl[j, c] = Qf[owner[j], n1 + j, c, l]
                info = 0
                for p in range(M):
                    piv = p
                    best = abs(Sl[p, n1 + p])
                    for q in range(p + 1, M):
                        cand = abs(Sl[q, n1 + p])
                        if cand > best:
                            best = cand
                            piv = q
                    if piv != p:
                        for c in range(D):
                            tmp = Sl[p, c]
                            Sl[p, c] = Sl[piv, c]
                            Sl[piv, c] = tmp
                    d = Sl[p, n1 + p]
                    if d == 0.0:
                        if info == 0:
                            info = p + 1
                        continue
                    for q in range(p + 1, M):
                        f = Sl[q, n1 + p] / d
                        if f != 0.0:
                            for c in range(D):
                                Sl[q, c] -= f * Sl[p, c]
                for p in range(M - 1, -1, -1):
                    d = Sl[p, n1 + p]
                    for c in range(n1):
                        s = Sl[p, c]
                        for q in range(p + 1, M):
                            s -= Sl[p, n1 + q] * X[q, c, l]
                        X[p, c, l] = s / d if d != 0.0 else np.nan
                if info != 0:
                    ok[b0 + l] = False
            So = sol_all[b0 : b0 + L, t]
            for j in range(M):
                for c in range(n1):
                    for l in range(L):
                        So[l, j, c] = X[j, c, l]
            # Every agent's own-control Hessian must be positive definite (Cholesky) and
            # every gain finite.
            for l in range(L):
                good = ok[b0 + l]
                for j in range(M):
                    for c in range(n1):
                        if not np.isfinite(X[j, c, l]):
                            good = False
                for i in range(N):
                    s0 = ctrl_start[i]
                    for a in range(s0, ctrl_start[i + 1]):
                        for c in range(s0, a + 1):
                            v = Oo[l, a, c]
                            for k in range(s0, c):
                                v -= Lc[a, k] * Lc[c, k]
                            if a == c:
                                if not v > 0.0:
                                    good = False
                                    v = 1.0
                                Lc[a, a] = np.sqrt(v)
                            else:
                                Lc[a, c] = v / Lc[c, c]
                ok[b0 + l] = good
            # V~ <- K~' Qf~ K~ with K~ = [[I], [-X]]: QK = Qf~ K~ (its rows of x~ only
            # on and above the diagonal, the symmetric part is all V~ needs), then V~.
            for i in range(N):
                for r in range(D):
                    c0 = r if r < n1 else 0
                    for c in range(c0, n1):
                        for l in range(L):
                            QK[r, c, l] = Qf[i, r, c, l]
                    for j in range(M):
                        for c in range(c0, n1):
                            for l in range(L):
                                QK[r, c, l] -= Qf[i, r, n1 + j, l] * X[j, c, l]
                for r in range(n1):
                    for c in range(r, n1):
                        for l in range(L):
                            V[i, r, c, l] = QK[r, c, l]
                    for j in range(M):
                        for c in range(r, n1):
                            for l in range(L):
                                V[i, r, c, l] -= X[j, r, l] * QK[n1 + j, c, l]
                    for c in range(r + 1, n1):
                        for l in range(L):
                            V[i, c, r, l] = V[i, r, c, l]
            if keep_values or t == 0:
                Vo = V_all[t if keep_values else 0, b0 : b0 + L]
                for r in range(n1):
                    for i in range(N):
                        for c in range(n1):
                            for l in range(L):
                                Vo[l, r, i, c] = V[i, r, c, l]


def set_threads(threads: int) -> None:
    """Use ``threads`` of numba's pool (at most its size) in the kernels (1: serial)."""
    _THREADS[0] = max(1, min(threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


lq_backward = _parallel_kernel(_lq_backward_py)


@numba.njit(cache=True, nogil=True)
def nonzero_pattern(X: np.ndarray) -> np.ndarray:
    """(r, c) bool: the entries of the matrices X (S, r, c) nonzero in any of them."""
    S, R, Cc = X.shape
    out = np.zeros((R, Cc), dtype=np.bool_)
    for s in range(S):
        for r in range(R):
            for c in range(Cc):
                if X[s, r, c] != 0.0:
                    out[r, c] = True
    return out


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
    N = models.shape[0]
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
            for i in range(N):
                o, c, dt = x_start[i], u_start[i], dts[i]
                a0, a1 = us[q, t, c], us[q, t, c + 1]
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
            for k in range(n):
                xs[q, t + 1, k] = x[k]


rollout_feedback = _parallel_kernel(_rollout_feedback_py)


@numba.njit(cache=True, nogil=True)
def finite_rows(flat: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(b,) bool: whether the rows ``rows`` of flat (T, K, b) are finite in each game
    (x * 0 is 0 for finite x and NaN for inf or NaN, and NaN survives a sum)."""
    T, _, b = flat.shape
    acc = np.zeros(b)
    for t in range(T):
        for e in range(rows.shape[0]):
            row = flat[t, rows[e]]
            for l in range(b):
                acc[l] += row[l] * 0.0
    return acc == 0.0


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


def _expand_features_py(
    X: np.ndarray,
    U: np.ndarray,
    loc_int: np.ndarray,
    loc_eps: np.ndarray,
    loc_off: np.ndarray,
    loc_w: np.ndarray,
    pair_int: np.ndarray,
    pair_flt: np.ndarray,
    pair_w: np.ndarray,
    pair_rad: np.ndarray,
    terminal: np.ndarray,
    convexify: bool,
    C: np.ndarray,
    Q_T: np.ndarray,
    l_T: np.ndarray,
) -> None:
    """Gradients and Hessians of built-in feature costs, added into the homogeneous
    stage matrices (as :func:`madg.solve.approximate._structured_expansion` does).

    Args:
        X: (B, T+1, n) states; U: (B, T, M) controls.
        loc_int: (F, 7) local features: agent, code (``SQUARED`` or ``SMOOTH_NORM``), k,
            then k <= 4 input coordinates of z = (x, u) (controls offset by n).
        loc_eps: (F,) smoothing of ``SMOOTH_NORM``; loc_off: (B, T+1, F, 4) what the
            residual subtracts (goal, reference or 0); loc_w: (B, F) weights.
        pair_int: (P, 4 + J) pairwise features: agent, code (``INVERSE_DISTANCE`` or
            ``COLLISION``), own position coordinate, J' <= J, then the others' position
            coordinates; pair_flt: (P, 3) eps, scale, power; pair_w, pair_rad: (B, P)
            weights and radii.
        terminal: (N,) whether agent i's state features count at the final step.
        convexify: project each pair's 2x2 Hessian onto the PSD cone (the local
            features are convex with non-negative weights; the caller checks).
        C: (T, N, D, D, B) stage matrices (added into); Q_T (B, N, n, n), l_T (B, N, n)
            terminal Hessians and gradients (added into).
    """
    Bsz, T1, n = X.shape
    T = T1 - 1
    F = loc_int.shape[0]
    P = pair_int.shape[0]
    # Steps in parallel, games innermost: consecutive games write consecutive entries of
    # C (its games-innermost layout), and no two steps write the same entry.
    for t in numba.prange(T1):
        d = np.empty(4)
        zi = np.empty(4, dtype=np.int64)
        g = np.empty(4)
        h = np.empty((4, 4))
        last = t == T
        for b in range(Bsz):
            for f in range(F):
                i, code, k = loc_int[f, 0], loc_int[f, 1], loc_int[f, 2]
                has_u = False
                for j in range(k):
                    c = loc_int[f, 3 + j]
                    if c >= n:
                        has_u = True
                if last and (has_u or not terminal[i]):
                    continue
                w = loc_w[b, f]
                for j in range(k):
                    c = loc_int[f, 3 + j]
                    v = U[b, t, c - n] if c >= n else X[b, t, c]
                    d[j] = v - loc_off[b, t, f, j]
                    zi[j] = c + 1 if c >= n else c  # homogeneous (x, 1, u)
                if code == SQUARED:
                    for j in range(k):
                        g[j] = 2.0 * w * d[j]
                        for j2 in range(k):
                            h[j, j2] = 2.0 * w if j == j2 else 0.0
                else:
                    s2 = loc_eps[f]
                    for j in range(k):
                        s2 += d[j] * d[j]
                    inv = 1.0 / np.sqrt(s2)
                    for j in range(k):
                        g[j] = d[j] * inv
                    for j in range(k):
                        for j2 in range(k):
                            e = 1.0 if j == j2 else 0.0
                            h[j, j2] = w * inv * (e - g[j] * g[j2])
                    for j in range(k):
                        g[j] *= w
                if last:
                    for j in range(k):
                        l_T[b, i, zi[j]] += g[j]
                        for j2 in range(k):
                            Q_T[b, i, zi[j], zi[j2]] += h[j, j2]
                else:
                    for j in range(k):
                        C[t, i, zi[j], n, b] += g[j]
                        C[t, i, n, zi[j], b] += g[j]
                        for j2 in range(k):
                            C[t, i, zi[j], zi[j2], b] += h[j, j2]
            for p in range(P):
                i, code, p0, J = pair_int[p, 0], pair_int[p, 1], pair_int[p, 2], pair_int[p, 3]
                if last and not terminal[i]:
                    continue
                w = pair_w[b, p]
                for q in range(J):
                    o = pair_int[p, 4 + q]
                    dx = X[b, t, p0] - X[b, t, o]
                    dy = X[b, t, p0 + 1] - X[b, t, o + 1]
                    r = np.sqrt(dx * dx + dy * dy + 1e-12)
                    if code == INVERSE_DISTANCE:
                        iv = 1.0 / (r + pair_flt[p, 0])
                        f1 = -iv * iv
                        f2 = 2.0 * iv * iv * iv
                    else:
                        sc, pw = pair_flt[p, 1], pair_flt[p, 2]
                        raw = sc * (r - 2.0 * pair_rad[b, p]) + 1.0
                        if raw > 1e-3:
                            f1 = -pw * sc * raw ** (-pw - 1.0)
                            f2 = pw * (pw + 1.0) * sc * sc * raw ** (-pw - 2.0)
                        else:
                            f1 = 0.0
                            f2 = 0.0
                    ir = 1.0 / r
                    g0 = w * f1 * ir * dx
                    g1 = w * f1 * ir * dy
                    al = (f2 - f1 * ir) * ir * ir
                    h00 = w * (al * dx * dx + f1 * ir)
                    h01 = w * (al * dx * dy)
                    h11 = w * (al * dy * dy + f1 * ir)
                    if convexify:
                        m = 0.5 * (h00 + h11)
                        rad = np.sqrt((0.5 * (h00 - h11)) ** 2 + h01 * h01)
                        lo, hi = m - rad, m + rad
                        if lo < 0.0:
                            if hi <= 0.0:
                                h00 = h01 = h11 = 0.0
                            else:
                                sca = hi / max(2.0 * rad, 1e-300)
                                h00 = sca * (h00 - lo)
                                h01 = sca * h01
                                h11 = sca * (h11 - lo)
                    if last:
                        l_T[b, i, p0] += g0
                        l_T[b, i, p0 + 1] += g1
                        l_T[b, i, o] -= g0
                        l_T[b, i, o + 1] -= g1
                        for (ra, rb, sg) in ((p0, p0, 1.0), (p0, o, -1.0), (o, p0, -1.0),
                                             (o, o, 1.0)):
                            Q_T[b, i, ra, rb] += sg * h00
                            Q_T[b, i, ra, rb + 1] += sg * h01
                            Q_T[b, i, ra + 1, rb] += sg * h01
                            Q_T[b, i, ra + 1, rb + 1] += sg * h11
                    else:
                        C[t, i, p0, n, b] += g0
                        C[t, i, n, p0, b] += g0
                        C[t, i, p0 + 1, n, b] += g1
                        C[t, i, n, p0 + 1, b] += g1
                        C[t, i, o, n, b] -= g0
                        C[t, i, n, o, b] -= g0
                        C[t, i, o + 1, n, b] -= g1
                        C[t, i, n, o + 1, b] -= g1
                        for (ra, rb, sg) in ((p0, p0, 1.0), (p0, o, -1.0), (o, p0, -1.0),
                                             (o, o, 1.0)):
                            C[t, i, ra, rb, b] += sg * h00
                            C[t, i, ra, rb + 1, b] += sg * h01
                            C[t, i, ra + 1, rb, b] += sg * h01
                            C[t, i, ra + 1, rb + 1, b] += sg * h11


expand_features = _parallel_kernel(_expand_features_py)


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


linearize_builtin = _parallel_kernel(_linearize_builtin_py)
