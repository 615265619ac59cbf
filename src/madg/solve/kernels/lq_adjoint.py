"""The reverse-mode adjoint of the LQ game's backward recursion, compiled (numba): the
backward pass of the implicit gradient (:mod:`madg.solve.implicit`) on the CPU.

The compiled LQ pass (:func:`madg.solve.kernels.lq_pass.lq_pass`, every step's values
kept) records the homogeneous recursion of :func:`madg.solve.lq.solve_lq_game` (the one
:func:`madg.solve.differentiable.solve_lq_autograd` writes for autograd);
:class:`LQAdjoint` (prepared once per recursion, called once per set of seeds;
:func:`lq_adjoint_lanes` for one set) takes adjoints of the gains P and offsets a and
returns those of the homogeneous stage matrices C_t, of the terminal values and of the
dynamics (A_t, B_t),
what autograd through ``solve_lq_autograd`` gives (tests/solve/test_lq_adjoint.py
compares them in float64). Per step, with
W = [[A, 0, B], [0, 1, 0]] and agent i's Q^i = W'V^i_{t+1}W + C^i_t:

    rows_m = Q^{owner(m)}_{n+1+m, :},  [P a] = S^-1 Y  (S, Y: the control and the state
    columns of the rows),  K = [I; -[P a]],  V^i_t = sym(K'Q^iK);

the adjoint runs it backwards in t (dQ^i = K dV^i K', dK = 2 sum_i Q^i K dV^i,
dY = S^-T d[P a], dS = -dY [P a]', dV^i_{t+1} = W dQ^i W', dW = V^i W (dQ^i + dQ^i')).
"""

from __future__ import annotations

import numba
import numpy as np

from madg.solve.kernels.lq_pass import LANES, nonzero_pattern, sparse_columns
from madg.solve.kernels.lq_step import (
    ONE_LANE,
    ONE_LANE_MAX,
    gather_dynamics,
    load_values,
    one_lane_copy,
    value_times_dynamics,
)
from madg.solve.kernels.runtime import parallel_kernel, thread_count


@numba.njit(cache=True, nogil=True, inline="always")
def _products_and_control_rows(
    G: np.ndarray, Qc: np.ndarray, Vb: np.ndarray, Ct: np.ndarray, Ab: np.ndarray,
    Bb: np.ndarray, a_ptr: np.ndarray, a_row: np.ndarray, b_ptr: np.ndarray,
    b_row: np.ndarray, L: int,
) -> None:
    """For every agent i of a block (games innermost): G^i (n+1, D, L) = V^i W (the
    values Vb (N, n+1, n+1, L), the sparse columns of A and B, as the forward step's) and
    Qc^i (M, D, L), the control rows of Q^i = W'G^i + C^i (Ct (N, D, D, L): one step's
    stage matrices)."""
    N, n1, D = G.shape[0], G.shape[1], G.shape[2]
    M = Qc.shape[1]
    for i in range(N):
        value_times_dynamics(G[i], Vb[i], Ab, Bb, a_ptr, a_row, b_ptr, b_row, L)
        for j in range(M):
            for q in range(D):
                for l in range(L):
                    Qc[i, j, q, l] = Ct[i, n1 + j, q, l]
                for e in range(b_ptr[j], b_ptr[j + 1]):
                    k = b_row[e]
                    for l in range(L):
                        Qc[i, j, q, l] += Bb[k, j, l] * G[i, k, q, l]


def _lq_adjoint_prepare_py(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray, V_all: np.ndarray,
    sol: np.ndarray, a_ptr: np.ndarray, a_row: np.ndarray, b_ptr: np.ndarray,
    b_row: np.ndarray, lanes: int, Si_all: np.ndarray, X_all: np.ndarray,
) -> None:
    """What every product of :func:`_lq_adjoint_lanes_py` reads and no seed changes, once
    per backward pass, games innermost: Si_all
    (T, M, M, b) S^-T (Gauss-Jordan with partial pivoting, per game; zero where S is
    exactly singular: such games are flagged and get no gradient) and X_all (T, M, n+1,
    b) the solution [P a]. Arguments as :func:`_lq_adjoint_lanes_py`'s."""
    nb, T, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    N = C.shape[1]
    n1 = n + 1
    D = n1 + M
    L = 1 if ONE_LANE else min(lanes, nb)
    nblocks = (nb + L - 1) // L
    for blk in numba.prange(nblocks):
        b0 = min(blk * L, nb - L)
        Av, Bv, solv = A[b0 : b0 + L], Bm[b0 : b0 + L], sol[b0 : b0 + L]
        Vv, Cv = V_all[:, b0 : b0 + L], C[..., b0 : b0 + L]
        Siv, Xv = Si_all[..., b0 : b0 + L], X_all[..., b0 : b0 + L]
        Vb = np.empty((N, n1, n1, L))
        G = np.empty((N, n1, D, L))
        Qc = np.empty((N, M, D, L))
        Ab = np.zeros((n, n, L))
        Bb = np.zeros((n, M, L))
        Sa = np.empty((M, 2 * M))
        for t in range(T):
            gather_dynamics(Ab, Bb, Av[:, t], Bv[:, t], a_ptr, a_row, b_ptr, b_row, L)
            load_values(Vb, Vv[t + 1], L)
            _products_and_control_rows(G, Qc, Vb, Cv[t], Ab, Bb, a_ptr, a_row, b_ptr, b_row, L)
            for m in range(M):
                for q in range(n1):
                    for l in range(L):
                        Xv[t, m, q, l] = solv[l, t, m, q]
            # S^-T game by game: [S' | I] reduced to [I | S^-T]
            for l in range(L):
                for m in range(M):
                    o = owner[m]
                    for q in range(M):
                        Sa[q, m] = Qc[o, m, n1 + q, l]  # S transposed
                        Sa[q, M + m] = 1.0 if q == m else 0.0
                singular = False
                for c in range(M):
                    piv = c
                    big = abs(Sa[c, c])
                    for r in range(c + 1, M):
                        if abs(Sa[r, c]) > big:
                            big, piv = abs(Sa[r, c]), r
                    if big == 0.0:
                        singular = True
                        break
                    if piv != c:
                        for q in range(2 * M):
                            Sa[c, q], Sa[piv, q] = Sa[piv, q], Sa[c, q]
                    d = 1.0 / Sa[c, c]
                    for q in range(2 * M):
                        Sa[c, q] *= d
                    for r in range(M):
                        if r != c:
                            f = Sa[r, c]
                            if f != 0.0:
                                for q in range(2 * M):
                                    Sa[r, q] -= f * Sa[c, q]
                for r in range(M):
                    for q in range(M):
                        Siv[t, r, q, l] = 0.0 if singular else Sa[r, M + q]


def _lq_adjoint_lanes_py(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray, V_all: np.ndarray,
    Si_all: np.ndarray, X_all: np.ndarray,
    dsol: np.ndarray, drows: np.ndarray, dV0: np.ndarray, seeded: bool,
    a_ptr: np.ndarray, a_row: np.ndarray, b_ptr: np.ndarray,
    b_row: np.ndarray, ga_ptr: np.ndarray, ga_row: np.ndarray, gb_ptr: np.ndarray,
    gb_row: np.ndarray, mQ: np.ndarray, ml: np.ndarray, mR: np.ndarray, mH: np.ndarray,
    mr: np.ndarray, mQT: np.ndarray, mlT: np.ndarray, lanes: int, dQo: np.ndarray,
    dlo: np.ndarray, dRo: np.ndarray,
    dHo: np.ndarray, dro: np.ndarray, dQT: np.ndarray, dlT: np.ndarray, dA: np.ndarray,
    dB: np.ndarray,
) -> None:
    """The adjoint for seeds dsol (b, T, M, n+1) = [dP da] (and, where ``seeded``,
    drows (b, T, M, D), seeds of the control rows of the Q^i, rows_m = Q^{owner(m)}_{n+1+m,
    :}, whose columns n and n+1.. are the control gradients y and the coupled matrix S, and
    dV0 (b, N, n+1, n+1), seeds of the first step's values V^i_0): writes the adjoints of the
    stage blocks (dQo, dlo, dRo, dHo, dro: (N, b, T, ...), agent-major: one agent's
    block of them is contiguous, what the expansion's backward reads), of the terminal
    values (dQT, dlT: (N, b, ...)) and of the dynamics (dA (b, T, n, n), dB (b, T, n,
    M)), with games in blocks of ``lanes`` side by side, innermost (SIMD), the products
    with W skipping the entries of A and B that are zero in every game and step (a_ptr,
    a_row / b_ptr, b_row: compressed sparse columns, as :mod:`.lq_pass`), reading what
    :func:`_lq_adjoint_prepare_py` kept of the recursion :mod:`.lq_pass` recorded, and
    the recursion's values V_all (T+1, b, n+1, N, n+1) and stage matrices C (T, N, D, D,
    b), from which G = V W and the control rows of Q^i are formed again (keeping G for
    every step, T N (n+1) D a game, was slower: 56 MB read back per product at 500
    crossing games; so were the control rows read back). dA and dB are
    written on the entries ga_*, gb_* (compressed sparse columns: the entries of A and B
    that may move with the nominal or the parameters), and left as they are elsewhere."""
    nb, T, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    N = C.shape[1]
    n1 = n + 1
    D = n1 + M
    L = 1 if ONE_LANE else min(lanes, nb)
    nblocks = (nb + L - 1) // L
    for blk in numba.prange(nblocks):
        b0 = min(blk * L, nb - L)
        # views of the block's games: their indices are provably non-negative, which lets
        # the compiler drop negative-index handling and vectorize (as in .lq_pass)
        Av, Bv, dsolv = A[b0 : b0 + L], Bm[b0 : b0 + L], dsol[b0 : b0 + L]
        drowsv, dV0v = drows[b0 : b0 + L], dV0[b0 : b0 + L]
        Cv = C[..., b0 : b0 + L]
        dAv, dBv = dA[b0 : b0 + L], dB[b0 : b0 + L]
        dQv, dlv, dRv = dQo[:, b0 : b0 + L], dlo[:, b0 : b0 + L], dRo[:, b0 : b0 + L]
        dHv, drv = dHo[:, b0 : b0 + L], dro[:, b0 : b0 + L]
        dQTv, dlTv = dQT[:, b0 : b0 + L], dlT[:, b0 : b0 + L]
        Siv, Xv = Si_all[..., b0 : b0 + L], X_all[..., b0 : b0 + L]
        Vb = np.empty((N, n1, n1, L))
        G = np.empty((N, n1, D, L))
        Qc = np.empty((N, M, D, L))
        dQ = np.empty((N, D, D, L))
        dV = np.zeros((N, n1, n1, L))
        dVs = np.empty((n1, n1, L))
        KdV = np.empty((D, n1, L))
        X = np.empty((M, n1, L))
        dX = np.empty((M, n1, L))
        dY = np.empty((M, n1, L))
        E = np.empty((n1, D, L))
        dQs = np.empty((D, D, L))
        Ab = np.zeros((n, n, L))
        Bb = np.zeros((n, M, L))
        acc = np.empty(L)
        if seeded:
            for i in range(N):
                for p in range(n1):
                    for q in range(n1):
                        for l in range(L):
                            dV[i, p, q, l] = dV0v[l, i, p, q]
        for t in range(T):
            gather_dynamics(Ab, Bb, Av[:, t], Bv[:, t], a_ptr, a_row, b_ptr, b_row, L)
            for m in range(M):
                for q in range(n1):
                    for l in range(L):
                        X[m, q, l] = Xv[t, m, q, l]
                        dX[m, q, l] = dsolv[l, t, m, q]
            load_values(Vb, V_all[t + 1, b0 : b0 + L], L)
            # G = V W and the control rows of Q (formed again: read back from memory they
            # cost more than they take to form)
            _products_and_control_rows(G, Qc, Vb, Cv[t], Ab, Bb, a_ptr, a_row, b_ptr, b_row, L)
            for i in range(N):
                for p in range(n1):
                    for q in range(n1):
                        for l in range(L):
                            dVs[p, q, l] = 0.5 * (dV[i, p, q, l] + dV[i, q, p, l])
                for p in range(n1):
                    for q in range(n1):
                        for l in range(L):
                            KdV[p, q, l] = dVs[p, q, l]
                for m in range(M):
                    for q in range(n1):
                        for l in range(L):
                            KdV[n1 + m, q, l] = 0.0
                        for r in range(n1):
                            for l in range(L):
                                KdV[n1 + m, q, l] -= X[m, r, l] * dVs[r, q, l]
                for p in range(D):
                    for q in range(n1):
                        for l in range(L):
                            dQ[i, p, q, l] = KdV[p, q, l]
                    for m in range(M):
                        for l in range(L):
                            dQ[i, p, n1 + m, l] = 0.0
                        for r in range(n1):
                            for l in range(L):
                                dQ[i, p, n1 + m, l] -= KdV[p, r, l] * X[m, r, l]
                for m in range(M):
                    for q in range(n1):
                        for p in range(D):
                            for l in range(L):
                                dX[m, q, l] -= 2.0 * Qc[i, m, p, l] * KdV[p, q, l]
            # dY = S^-T dX (S' dY = dX), dS = -dY X'
            for m in range(M):
                for q in range(n1):
                    for l in range(L):
                        dY[m, q, l] = 0.0
                    for p in range(M):
                        for l in range(L):
                            dY[m, q, l] += Siv[t, m, p, l] * dX[p, q, l]
            for m in range(M):
                o = owner[m]
                for q in range(n1):
                    for l in range(L):
                        dQ[o, n1 + m, q, l] += dY[m, q, l]
                for q in range(M):
                    for l in range(L):
                        acc[l] = 0.0
                    for r in range(n1):
                        for l in range(L):
                            acc[l] += dY[m, r, l] * X[q, r, l]
                    for l in range(L):
                        dQ[o, n1 + m, n1 + q, l] -= acc[l]
                if seeded:  # the rows' own seeds (y and S)
                    for q in range(D):
                        for l in range(L):
                            dQ[o, n1 + m, q, l] += drowsv[l, t, m, q]
            # the blocks of C ([[Q, l, H'], [l', 0, r'], [H, r, R]]), agent by agent and
            # game by game: each (agent, game)'s entries are contiguous in the outputs
            # (only the entries in the masks: the others stay as they are, zero)
            for i in range(N):
                for l in range(L):
                    for p in range(n):
                        for q in range(n):
                            if mQ[i, p, q]:
                                dQv[i, l, t, p, q] = dQ[i, p, q, l]
                        if ml[i, p]:
                            dlv[i, l, t, p] = dQ[i, p, n, l] + dQ[i, n, p, l]
                    for j in range(M):
                        for q in range(M):
                            if mR[i, j, q]:
                                dRv[i, l, t, j, q] = dQ[i, n1 + j, n1 + q, l]
                        for q in range(n):
                            if mH[i, j, q]:
                                dHv[i, l, t, j, q] = dQ[i, n1 + j, q, l] + dQ[i, q, n1 + j, l]
                        if mr[i, j]:
                            drv[i, l, t, j] = dQ[i, n1 + j, n, l] + dQ[i, n, n1 + j, l]
            for i in range(N):
                # E = W dQ
                for k in range(n1):
                    for q in range(D):
                        for l in range(L):
                            E[k, q, l] = 0.0
                for q in range(D):
                    for p in range(n):
                        for e in range(a_ptr[p], a_ptr[p + 1]):
                            k = a_row[e]
                            for l in range(L):
                                E[k, q, l] += Ab[k, p, l] * dQ[i, p, q, l]
                    for j in range(M):
                        for e in range(b_ptr[j], b_ptr[j + 1]):
                            k = b_row[e]
                            for l in range(L):
                                E[k, q, l] += Bb[k, j, l] * dQ[i, n1 + j, q, l]
                    for l in range(L):
                        E[n, q, l] = dQ[i, n, q, l]
                # dV_{t+1} = E W'
                for k in range(n1):
                    for r in range(n1):
                        for l in range(L):
                            dV[i, k, r, l] = 0.0
                    for l in range(L):
                        dV[i, k, n, l] = E[k, n, l]
                    for q in range(n):
                        for e in range(a_ptr[q], a_ptr[q + 1]):
                            r = a_row[e]
                            for l in range(L):
                                dV[i, k, r, l] += E[k, q, l] * Ab[r, q, l]
                    for j in range(M):
                        for e in range(b_ptr[j], b_ptr[j + 1]):
                            r = b_row[e]
                            for l in range(L):
                                dV[i, k, r, l] += E[k, n1 + j, l] * Bb[r, j, l]
                # dW = G (dQ + dQ'), dense in A's and B's entries
                for p in range(D):
                    for q in range(D):
                        for l in range(L):
                            dQs[p, q, l] = dQ[i, p, q, l] + dQ[i, q, p, l]
                # dW[k, c] = (G (dQ + dQ'))[k, c] on the entries of A and B that may move
                for c in range(n + M):
                    cc = c if c < n else c + 1
                    ptr, rows = (ga_ptr, ga_row) if c < n else (gb_ptr, gb_row)
                    cj = c if c < n else c - n
                    for e in range(ptr[cj], ptr[cj + 1]):
                        k = rows[e]
                        for l in range(L):
                            acc[l] = 0.0
                        for p in range(D):
                            for l in range(L):
                                acc[l] += G[i, k, p, l] * dQs[p, cc, l]
                        if c < n:
                            for l in range(L):
                                if i == 0:
                                    dAv[l, t, k, cj] = acc[l]
                                else:
                                    dAv[l, t, k, cj] += acc[l]
                        else:
                            for l in range(L):
                                if i == 0:
                                    dBv[l, t, k, cj] = acc[l]
                                else:
                                    dBv[l, t, k, cj] += acc[l]
        for i in range(N):
            for p in range(n):
                for q in range(n):
                    if mQT[i, p, q]:
                        for l in range(L):
                            dQTv[i, l, p, q] = dV[i, p, q, l]
                if mlT[i, p]:
                    for l in range(L):
                        dlTv[i, l, p] = dV[i, p, n, l] + dV[i, n, p, l]


_prepare_lanes = parallel_kernel(_lq_adjoint_prepare_py)
_prepare_one_lane = parallel_kernel(one_lane_copy(_lq_adjoint_prepare_py))
_adjoint_lanes = parallel_kernel(_lq_adjoint_lanes_py)
_adjoint_one_lane = parallel_kernel(one_lane_copy(_lq_adjoint_lanes_py))
"""The adjoint in blocks of one game (:data:`.lq_step.ONE_LANE`), for one or two games."""


def cost_block_shapes(N: int, n: int, M: int) -> dict[str, tuple[int, ...]]:
    """The per-step (per-game) shapes of the cost blocks' adjoints, by LQ field: what
    :class:`LQAdjoint`'s ``wanted`` masks have."""
    return {"Q": (N, n, n), "l": (N, n), "R": (N, M, M), "H": (N, M, n), "r": (N, M),
            "Q_T": (N, n, n), "l_T": (N, n)}


class LQAdjoint:
    """The adjoint of one recorded LQ recursion, prepared for many seeds: what no seed
    changes (:func:`_lq_adjoint_prepare_py`) is computed once here, and each call runs
    :func:`_lq_adjoint_lanes_py` for one set of seeds.

    Args: the recursion :func:`madg.solve.kernels.lq_pass.lq_pass` recorded (A (b, T,
    n, n), Bm (b, T, n, M), C (T, N, D, D, b) with any state shift included: the adjoint
    reads only its control rows; owner (M,) the agent of each control; V_all (T+1, b,
    n+1, N, n+1), sol (b, T, M, n+1)); ``moving``: (n, n), (n, M) masks of the entries of
    A and B whose adjoints are wanted (the others are returned as 0), all by default;
    ``wanted``: masks of the cost blocks' entries whose adjoints are wanted, by field
    (Q (N, n, n), l (N, n), R (N, M, M), H (N, M, n), r (N, M), Q_T, l_T: the others
    are returned as 0, and their writes, most of a product's output at the crossing,
    skipped), all by default; ``lanes``: games side by side.
    """

    def __init__(
        self, A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray,
        V_all: np.ndarray, sol: np.ndarray,
        moving: tuple[np.ndarray, np.ndarray] | None = None,
        wanted: dict[str, np.ndarray] | None = None, lanes: int = LANES,
    ) -> None:
        nb, T, n = A.shape[:3]
        N, M = C.shape[1], Bm.shape[3]
        n1 = n + 1
        self.A, self.Bm, self.C, self.owner = A, Bm, C, owner
        self.V_all, self.lanes = V_all, lanes
        self.a_cols = sparse_columns(nonzero_pattern(A.reshape(nb * T, n, n)))
        self.b_cols = sparse_columns(nonzero_pattern(Bm.reshape(nb * T, n, M)))
        if moving is None:
            moving = (np.ones((n, n), dtype=np.bool_), np.ones((n, M), dtype=np.bool_))
        self.moving_cols = (*sparse_columns(moving[0]), *sparse_columns(moving[1]))
        shapes = cost_block_shapes(N, n, M)
        wanted = wanted or {}
        self.masks = tuple(np.ascontiguousarray(wanted[k], dtype=np.bool_) if k in wanted
                           else np.ones(sh, dtype=np.bool_) for k, sh in shapes.items())
        for k, mask in zip(shapes, self.masks, strict=True):
            if mask.shape != shapes[k]:
                raise ValueError(f"the mask of {k} has shape {mask.shape}, not {shapes[k]}")
        self.Si_all = np.empty((T, M, M, nb))
        self.X_all = np.empty((T, M, n1, nb))
        self.one_lane = nb <= ONE_LANE_MAX  # too few games to fill a block's vectors
        prepare = _prepare_one_lane if self.one_lane else _prepare_lanes
        prepare(A, Bm, C, owner, V_all, sol, *self.a_cols, *self.b_cols, lanes,
                self.Si_all, self.X_all,
                threads=1 if self.one_lane else thread_count())
        # the outputs, reused by every call (fresh arrays cost page faults each time),
        # agent-major, zero outside the masks, and the views of them in the LQ game's
        # layout
        self.out = {
            "Q": np.zeros((N, nb, T, n, n)), "l": np.zeros((N, nb, T, n)),
            "R": np.zeros((N, nb, T, M, M)), "H": np.zeros((N, nb, T, M, n)),
            "r": np.zeros((N, nb, T, M)), "Q_T": np.zeros((N, nb, n, n)),
            "l_T": np.zeros((N, nb, n)), "A": np.zeros_like(A), "B": np.zeros_like(Bm),
        }
        self.views = {k: v if k in ("A", "B") else
                      np.moveaxis(v, 0, 1 if k in ("Q_T", "l_T") else 2)
                      for k, v in self.out.items()}

    def __call__(self, dsol: np.ndarray, drows: np.ndarray | None = None,
                 dV0: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Adjoints of the LQ game's fields (A, B, Q, l, R, H, r, Q_T, l_T, by name, in
        their shapes: (b, T, N, n, n) for Q, ...) for seeds dsol (b, T, M, n+1) =
        [dP da] and, optionally, drows (b, T, M, D) of the control rows (y, S) and dV0
        (b, N, n+1, n+1) of the first step's values (:func:`_lq_adjoint_lanes_py`; both
        or neither); the arrays are views of this object's (agent-major for the cost
        blocks), overwritten by its next call."""
        out = self.out
        seeded = drows is not None
        if seeded != (dV0 is not None):
            raise ValueError("drows and dV0 are given together or not at all")
        if drows is None or dV0 is None:
            drows = dV0 = np.zeros((1, 1, 1, 1))
        kernel = _adjoint_one_lane if self.one_lane else _adjoint_lanes
        kernel(self.A, self.Bm, self.C, self.owner, self.V_all, self.Si_all, self.X_all,
               dsol, drows, dV0, seeded, *self.a_cols, *self.b_cols,
               *self.moving_cols, *self.masks, self.lanes, out["Q"], out["l"], out["R"], out["H"],
               out["r"], out["Q_T"], out["l_T"], out["A"], out["B"],
               threads=1 if self.one_lane else thread_count())
        return self.views


def lq_adjoint_lanes(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray,
    V_all: np.ndarray, sol: np.ndarray, dsol: np.ndarray,
    moving: tuple[np.ndarray, np.ndarray] | None = None, lanes: int = LANES,
) -> dict[str, np.ndarray]:
    """Adjoints of the LQ game's fields for one set of seeds dsol = [dP da]
    (:class:`LQAdjoint`, prepared and called once)."""
    return dict(LQAdjoint(A, Bm, C, owner, V_all, sol, moving, lanes=lanes)(dsol))


def _rollout_adjoint_py(
    A: np.ndarray, Bm: np.ndarray, P: np.ndarray, vx: np.ndarray, vu: np.ndarray,
    lam: np.ndarray, nu: np.ndarray,
) -> None:
    """The adjoint of the closed-loop rollout x_{t+1} = f(x_t, u_t), u_t = u_bar_t -
    P_t (x_t - x_bar_t) - a_t on the nominal (A_t, B_t its Jacobians) for seeds vx
    (b, T+1, n), vu (b, T, M): lam (b, T+1, n) out, lam_t = vx_t + A_t' lam_{t+1} -
    P_t' nu_t; nu (b, T, M) out, nu_t = vu_t + B_t' lam_{t+1} (the adjoint of u_t)."""
    nb, T, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    for b in numba.prange(nb):
        for k in range(n):
            lam[b, T, k] = vx[b, T, k]
        for t in range(T - 1, -1, -1):
            for j in range(M):
                s = vu[b, t, j]
                for k in range(n):
                    s += Bm[b, t, k, j] * lam[b, t + 1, k]
                nu[b, t, j] = s
            for k in range(n):
                s = vx[b, t, k]
                for r in range(n):
                    s += A[b, t, r, k] * lam[b, t + 1, r]
                for j in range(M):
                    s -= P[b, t, j, k] * nu[b, t, j]
                lam[b, t, k] = s


_rollout_adjoint = parallel_kernel(_rollout_adjoint_py)


def rollout_adjoint(
    A: np.ndarray, Bm: np.ndarray, P: np.ndarray, vx: np.ndarray, vu: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(lam (b, T+1, n), nu (b, T, M)) of :func:`_rollout_adjoint_py` (float64 arrays)."""
    lam = np.empty(vx.shape)
    nu = np.empty(vu.shape)
    _rollout_adjoint(A, Bm, P, vx, vu, lam, nu, threads=thread_count())
    return lam, nu
