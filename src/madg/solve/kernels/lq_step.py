"""One step of the LQ game's backward pass on a block of games side by side (numba),
shared by the pass over stored stage matrices (:mod:`.lq_pass`) and the fused
candidate evaluation (:mod:`.fused`); the recursion is in :mod:`.lq_pass`'s docstring.

numba's cache keys a kernel on its own source file only: after editing this file,
clear the kernels' cache (``src/madg/solve/kernels/__pycache__/*.nbi``) so the callers
are compiled again.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from madg.solve.kernels.runtime import function_copy

ONE_LANE = False
"""A compile-time constant: False in the kernels as written, where the lane count L of a
block is read off its work arrays; True in their one-lane builds (:data:`lq_step_one_lane`,
:data:`madg.solve.kernels.fused.evaluate_one_lane`), where every loop over a block's
games has the constant trip count 1. The compiler then drops those loops, and the
matrices' own loops become the innermost ones: one game alone runs 1.5x faster so
(games innermost, a block of one game has no vector work at all). The numbers are the
same (the same operations in the same order; tested bitwise)."""

ONE_LANE_MAX = 2
"""Calls of at most this many games (or candidates) take the one-lane builds; from three
or four, blocks of games side by side are as fast or faster (BENCHMARKS.md, fourteenth
session)."""


def one_lane_copy(fn: Any, **overrides: Any) -> Any:
    """The Python function of the kernel ``fn`` for its one-lane build: :data:`ONE_LANE`
    read as True, and the globals in ``overrides`` (the one-lane builds of the kernels it
    calls) replaced (:func:`.runtime.function_copy`)."""
    return function_copy(getattr(fn, "py_func", fn), "_one_lane", ONE_LANE=True, **overrides)


@numba.njit(cache=True, nogil=True)
def step_workspace(N: int, n: int, M: int, L: int) -> tuple[np.ndarray, ...]:
    """The work arrays of :func:`lq_step` for a block of L games (N agents, n states, M
    controls): V, VW, Qf, Sw, X, QK, Ab, Bb, piv_ok, Sl, Lc, in its argument order (Ab
    and Bb zero: the entries of A and B that are never set stay zero)."""
    n1 = n + 1
    D = n1 + M
    return (np.empty((N, n1, n1, L)), np.empty((n1, D, L)), np.empty((N, D, D, L)),
            np.empty((M, D, L)), np.empty((M, n1, L)), np.empty((D, n1, L)),
            np.zeros((n, n, L)), np.zeros((n, M, L)), np.empty(L, dtype=np.bool_),
            np.empty((M, D)), np.empty((M, M)))


@numba.njit(cache=True, nogil=True, inline="always")
def zero(a: np.ndarray) -> None:
    """Every entry of the C-contiguous array ``a`` set to 0 in one flat loop (a loop nest
    over its axes starts an inner loop per row: at 8 agents the rows of the stage and
    work matrices are a fifth of the LQ step's inner loops)."""
    flat = a.reshape(a.size)
    for e in range(flat.size):
        flat[e] = 0.0


@numba.njit(cache=True, nogil=True, inline="always")
def gather_dynamics(
    Ab: np.ndarray, Bb: np.ndarray, At: np.ndarray, Bt: np.ndarray, a_ptr: np.ndarray,
    a_row: np.ndarray, b_ptr: np.ndarray, b_row: np.ndarray, L: int,
) -> None:
    """One step's dynamics of a block of L games with games innermost: Ab (n, n, L) and
    Bb (n, M, L) from At (L, n, n) and Bt (L, n, M), only at the entries of the sparse
    columns a_ptr/a_row and b_ptr/b_row (the others are left as they are: zero)."""
    n, M = Ab.shape[0], Bb.shape[1]
    for c in range(n):
        for e in range(a_ptr[c], a_ptr[c + 1]):
            k = a_row[e]
            for l in range(L):
                Ab[k, c, l] = At[l, k, c]
    for j in range(M):
        for e in range(b_ptr[j], b_ptr[j + 1]):
            k = b_row[e]
            for l in range(L):
                Bb[k, j, l] = Bt[l, k, j]


@numba.njit(cache=True, nogil=True, inline="always")
def load_values(V: np.ndarray, src: np.ndarray, L: int) -> None:
    """V (N, n+1, n+1, L), games innermost, from src (L, n+1, N, n+1), the layout the
    passes keep values in (V_all, V0, the terminal values)."""
    N, n1 = V.shape[0], V.shape[1]
    for i in range(N):
        for r in range(n1):
            for c in range(n1):
                for l in range(L):
                    V[i, r, c, l] = src[l, r, i, c]


@numba.njit(cache=True, nogil=True, inline="always")
def store_values(dst: np.ndarray, V: np.ndarray, L: int) -> None:
    """The inverse of :func:`load_values`: dst (L, n+1, N, n+1) from V."""
    N, n1 = V.shape[0], V.shape[1]
    for r in range(n1):
        for i in range(N):
            for c in range(n1):
                for l in range(L):
                    dst[l, r, i, c] = V[i, r, c, l]


@numba.njit(cache=True, nogil=True, inline="always")
def value_times_dynamics(
    VW: np.ndarray, V: np.ndarray, Ab: np.ndarray, Bb: np.ndarray, a_ptr: np.ndarray,
    a_row: np.ndarray, b_ptr: np.ndarray, b_row: np.ndarray, L: int,
) -> None:
    """VW (n+1, D, L) = V~ W~ for one agent's values V (n+1, n+1, L) and the block's
    dynamics (games innermost): x columns V A, the 1 column V's own, u columns V B, the
    products skipping the entries of A and B outside their sparse columns."""
    n1, D = V.shape[0], VW.shape[1]
    n = n1 - 1
    M = D - n1
    zero(VW)
    for r in range(n1):
        for l in range(L):
            VW[r, n, l] = V[r, n, l]
        for c in range(n):
            # The column's entries two at a time (a unicycle's v and theta columns have
            # three): fewer passes over the lanes.
            e, end = a_ptr[c], a_ptr[c + 1]
            while e + 2 <= end:
                k, k2 = a_row[e], a_row[e + 1]
                for l in range(L):
                    VW[r, c, l] += V[r, k, l] * Ab[k, c, l] + V[r, k2, l] * Ab[k2, c, l]
                e += 2
            if e < end:
                k = a_row[e]
                for l in range(L):
                    VW[r, c, l] += V[r, k, l] * Ab[k, c, l]
        for j in range(M):
            for e in range(b_ptr[j], b_ptr[j + 1]):
                k = b_row[e]
                for l in range(L):
                    VW[r, n1 + j, l] += V[r, k, l] * Bb[k, j, l]


@numba.njit(cache=True, nogil=True, inline="always")
def _four_products(a: np.ndarray, b: np.ndarray, j: int, c: int, l: int) -> float:
    """sum_{j'=j..j+3} a[j', l] b[j', c, l]."""
    return (a[j, l] * b[j, c, l] + a[j + 1, l] * b[j + 1, c, l]
            + a[j + 2, l] * b[j + 2, c, l] + a[j + 3, l] * b[j + 3, c, l])


@numba.njit(cache=True, nogil=True, inline="always")
def subtract_products(out: np.ndarray, a: np.ndarray, b: np.ndarray, c0: int, L: int) -> None:
    """out[c] -= sum_j a[j] b[j, c] for c = c0 .. (games innermost: out (C, L), a (J, L),
    b (J, C, L), all C-contiguous), the sum over j taken 8, then 4 at a time: one read
    and write of out a group instead of a term. The value update's two contractions
    over the controls (M (n+1)^2 per agent, most of the LQ step at many agents) run
    1.5x faster at 8 agents grouped."""
    C, J = out.shape[0], a.shape[0]
    j = 0
    while j + 8 <= J:
        for c in range(c0, C):
            for l in range(L):
                out[c, l] -= _four_products(a, b, j, c, l) + _four_products(a, b, j + 4, c, l)
        j += 8
    if j + 4 <= J:
        for c in range(c0, C):
            for l in range(L):
                out[c, l] -= _four_products(a, b, j, c, l)
        j += 4
    while j < J:
        for c in range(c0, C):
            for l in range(L):
                out[c, l] -= a[j, l] * b[j, c, l]
        j += 1


@numba.njit(cache=True, nogil=True)
def lq_step(
    Qf: np.ndarray,
    V: np.ndarray,
    VW: np.ndarray,
    Ab: np.ndarray,
    Bb: np.ndarray,
    Sw: np.ndarray,
    X: np.ndarray,
    QK: np.ndarray,
    piv_ok: np.ndarray,
    Sl: np.ndarray,
    Lc: np.ndarray,
    a_ptr: np.ndarray,
    a_row: np.ndarray,
    b_ptr: np.ndarray,
    b_row: np.ndarray,
    owner: np.ndarray,
    ctrl_start: np.ndarray,
    okb: np.ndarray,
    Yo: np.ndarray,
    Oo: np.ndarray,
    So: np.ndarray,
) -> None:
    """One backward step for the L games of a block (games innermost).

    Args:
        Qf: (N, D, D, L) holds every agent's stage matrices C~ on entry (zero outside
            what the expansion wrote) and Qf~ = C~ + W~'V~W~ on exit.
        V: (N, n+1, n+1, L) the values V~ of the next step on entry, this step's on exit.
        VW, Ab, Bb, Sw, X, QK, piv_ok, Sl, Lc: work arrays ((n+1, D, L), the block's
            dynamics (n, n, L) and (n, M, L) at the entries a_ptr/a_row and b_ptr/b_row
            name, (M, D, L), (M, n+1, L), (D, n+1, L), (L,), (M, D), (M, M)).
        owner: (M,) agent of each control; ctrl_start: (N + 1,) the agents' controls.
        okb: (L,) cleared where a coupled system is singular, an own-control block not
            positive definite or a gain not finite.
        Yo: out (L, M) y; Oo: out (L, M, M) the own-control blocks S^ii (only the block
            entries are written); So: out (L, M, n+1) [P | a].
    """
    N, D = Qf.shape[0], Qf.shape[1]
    L = 1 if ONE_LANE else Qf.shape[3]
    n = Ab.shape[0]
    M = Bb.shape[1]
    n1 = n + 1
    for i in range(N):
        # VW = V~ W~: x columns V A, the 1 column V's own, u columns V B.
        value_times_dynamics(VW, V[i], Ab, Bb, a_ptr, a_row, b_ptr, b_row, L)
        # Qf += W~' VW: x rows A' VW, the 1 row VW's, u rows B' VW.
        qrow, vrow = Qf[i, n].reshape(D * L), VW[n].reshape(D * L)
        for e in range(D * L):
            qrow[e] += vrow[e]
        for r in range(n):
            e, end = a_ptr[r], a_ptr[r + 1]
            while e + 2 <= end:
                k, k2 = a_row[e], a_row[e + 1]
                for c in range(D):
                    for l in range(L):
                        Qf[i, r, c, l] += Ab[k, r, l] * VW[k, c, l] + Ab[k2, r, l] * VW[k2, c, l]
                e += 2
            if e < end:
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
            okb[l] = False
    for j in range(M):
        for c in range(n1):
            for l in range(L):
                So[l, j, c] = X[j, c, l]
    # Every agent's own-control Hessian must be positive definite (Cholesky) and
    # every gain finite.
    for l in range(L):
        good = okb[l]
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
        okb[l] = good
    # V~ <- K~' Qf~ K~ with K~ = [[I], [-X]]: QK = Qf~ K~ (its rows of x~ only
    # on and above the diagonal, the symmetric part is all V~ needs), then V~.
    # X with its two axes swapped (Xt[r] contiguous for subtract_products), in Sw's
    # memory: the elimination is done with it, and it is refilled from Qf next step.
    Xt = Sw.reshape(Sw.size)[: n1 * M * L].reshape(n1, M, L)
    for j in range(M):
        for r in range(n1):
            for l in range(L):
                Xt[r, j, l] = X[j, r, l]
    for i in range(N):
        for r in range(D):
            c0 = r if r < n1 else 0
            for c in range(c0, n1):
                for l in range(L):
                    QK[r, c, l] = Qf[i, r, c, l]
            subtract_products(QK[r], Qf[i, r][n1:], X, c0, L)  # - Qf~ [0; X] rows
        for r in range(n1):
            for c in range(r, n1):
                for l in range(L):
                    V[i, r, c, l] = QK[r, c, l]
            subtract_products(V[i, r], Xt[r], QK[n1:], r, L)  # - X' (QK's u rows)
            for c in range(r + 1, n1):
                for l in range(L):
                    V[i, c, r, l] = V[i, r, c, l]


lq_step_one_lane = numba.njit(cache=True, nogil=True)(one_lane_copy(lq_step))
""":func:`lq_step` for blocks of one game (:data:`ONE_LANE`)."""
