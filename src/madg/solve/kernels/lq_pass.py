"""The LQ game's backward pass, compiled (numba), and its adaptor :func:`lq_pass`.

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
``torch.linalg.solve_ex`` does).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from torch import Tensor

from madg.solve.kernels.lq_step import (
    gather_dynamics,
    load_values,
    lq_step,
    step_workspace,
    store_values,
    zero,
)
from madg.solve.kernels.runtime import parallel_kernel, serves, thread_count

if TYPE_CHECKING:
    from madg.solve.lq import LQGame

LANES = 64
"""Games processed side by side in the LQ pass, for every problem size. Long runs of
games beat a block that fits the cache: at 500 games, 4 agents took 540 ms a pass with
13 games a block (the block's work arrays within 256 KB) and 290 ms with 64; 8 agents
(100 games) 1590 ms with 4 and 700 ms with 64."""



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
    L = min(lanes, Bsz)
    nblocks = (Bsz + L - 1) // L
    for blk in numba.prange(nblocks):
        b0 = min(blk * L, Bsz - L)  # the last block overlaps the one before (same results)
        V, VW, Qf, Sw, X, QK, Ab, Bb, piv_ok, Sl, Lc = step_workspace(N, n, M, L)
        # y through a contiguous block, as the fused kernel passes it: lq_step then has
        # one signature (a strided view of y_all would make numba compile it twice, ~7 s
        # more per build in the warm-up)
        Yw = np.empty((L, M))
        for l in range(L):
            ok[b0 + l] = True
        # Views of this block's games (indices into them are provably non-negative,
        # which lets the compiler drop negative-index handling and vectorize).
        VTb = VT[b0 : b0 + L]
        load_values(V, VTb, L)
        for t in range(T - 1, -1, -1):
            Cb = C[t, :, :, :, b0 : b0 + L]
            At_ = A[t, b0 : b0 + L]
            Bt_ = Bm[t, b0 : b0 + L]
            if keep_values and t == T - 1:
                store_values(V_all[T, b0 : b0 + L], V, L)
            # The block's dynamics with games innermost (only the entries used).
            gather_dynamics(Ab, Bb, At_, Bt_, a_ptr, a_row, b_ptr, b_row, L)
            zero(Qf)
            for i in range(N):
                for e in range(c_ptr[i], c_ptr[i + 1]):
                    r = c_idx[e] // D
                    c = c_idx[e] - r * D
                    for l in range(L):
                        Qf[i, r, c, l] = Cb[i, r, c, l]
            lq_step(Qf, V, VW, Ab, Bb, Sw, X, QK, piv_ok, Sl, Lc, a_ptr, a_row, b_ptr, b_row,
                    owner, ctrl_start, ok[b0 : b0 + L], Yw,
                    own_all[b0 : b0 + L, t], sol_all[b0 : b0 + L, t])
            for l in range(L):
                for j in range(M):
                    y_all[b0 + l, t, j] = Yw[l, j]
            if keep_values or t == 0:
                store_values(V_all[t if keep_values else 0, b0 : b0 + L], V, L)



lq_backward = parallel_kernel(_lq_backward_py)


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


def serves_game(game: LQGame) -> bool:
    """Whether the compiled pass serves this LQ game (float64 CPU tensors outside
    autograd, kernels not turned off)."""
    return serves(game.A, game.B, game.Q, game.l, game.R, game.Q_T, game.l_T, game.H, game.r)


def sparse_columns(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column pointers and row indices of the True entries of mask (r, c)."""
    nz = mask.T  # (c, r)
    ptr = np.zeros(nz.shape[0] + 1, dtype=np.int64)
    ptr[1:] = np.cumsum(nz.sum(1))
    return ptr, np.nonzero(nz)[1].astype(np.int64)


def _contiguous(v: Tensor) -> Tensor:
    return v if v.is_contiguous() else v.contiguous()


def lq_pass(
    game: LQGame, C: Tensor, At: Tensor, Bt: Tensor, V: Tensor, keep_values: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None:
    """The backward pass of ``game`` in the compiled kernel, from its stage matrices C
    (b, T, N, D, D), At (T, b, n, n), Bt (T, b, n, M) and the terminal values V
    (b, n+1, N, n+1), with the outputs of the torch pass (:func:`madg.solve.lq.solve_lq_game`); None
    when the kernel does not serve the game. Only the stage entries in
    ``game.pattern`` (N, D, D) are read (the others are zero), and of A and B only
    those in ``game.dyn_patterns`` (found here when not given)."""
    if not serves_game(game):
        return None
    control_dims = game.control_dims
    T, b, n, _ = At.shape
    M, N = Bt.shape[-1], len(control_dims)
    n1, D = n + 1, n + 1 + M
    Cs = _contiguous(C.permute(1, 2, 3, 4, 0))  # (T, N, D, D, b), the solver's layout
    At, Bt = _contiguous(At), _contiguous(Bt)
    # Entries of A and B nonzero in some game and step (compressed sparse columns): the
    # products skip the others.
    dyn_patterns = game.dyn_patterns
    if dyn_patterns is None:
        dyn_patterns = (
            nonzero_pattern(At.view(T * b, n, n).numpy()),
            nonzero_pattern(Bt.view(T * b, n, M).numpy()),
        )
    a_ptr, a_row = sparse_columns(dyn_patterns[0])
    b_ptr, b_row = sparse_columns(dyn_patterns[1])
    pattern = game.pattern
    if pattern is None:
        pattern = np.ones((N, D, D), dtype=bool)
    c_ptr = np.zeros(N + 1, dtype=np.int64)
    c_ptr[1:] = np.cumsum(pattern.reshape(N, -1).sum(1))
    c_idx = np.nonzero(pattern.reshape(N, -1))[1].astype(np.int64)
    owner = np.repeat(np.arange(N, dtype=np.int64), control_dims)
    ctrl_start = np.concatenate([[0], np.cumsum(control_dims)]).astype(np.int64)
    # Batch-first storage (what the solver keeps), returned as time-major views.
    sol_all = At.new_empty(b, T, M, n1)
    y_all = At.new_empty(b, T, M)
    own = At.new_zeros(b, T, M, M)
    ok = torch.empty(b, dtype=torch.bool)
    V_all = At.new_empty(T + 1 if keep_values else 1, b, n1, N, n1)
    lq_backward(
        Cs.numpy(),
        At.numpy(),
        Bt.numpy(),
        V.numpy(),
        owner,
        a_ptr,
        a_row,
        b_ptr,
        b_row,
        c_ptr,
        c_idx,
        ctrl_start,
        keep_values,
        LANES,
        sol_all.numpy(),
        y_all.numpy(),
        own.numpy(),
        ok.numpy(),
        V_all.numpy(),
        threads=thread_count(),
    )
    return sol_all.transpose(0, 1), y_all.transpose(0, 1), own.transpose(0, 1), ok, V_all
