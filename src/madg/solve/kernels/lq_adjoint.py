"""The LQ game's backward recursion and its reverse-mode adjoint, compiled (numba): the
backward pass of the implicit gradient (:mod:`madg.solve.implicit`) on the CPU.

:func:`lq_record` runs the homogeneous recursion of :func:`madg.solve.lq.solve_lq_game`
(the one :func:`madg.solve.differentiable.solve_lq_autograd` writes for autograd) and keeps
every step's value matrices V_t and solutions [P_t a_t]; :func:`lq_adjoint` takes
adjoints of P and a and returns those of the homogeneous stage matrices C_t, of the
terminal values and of the dynamics (A_t, B_t), exactly what autograd through
``solve_lq_autograd`` gives (tests/solve/test_lq_adjoint.py compares them). Per step, with
W = [[A, 0, B], [0, 1, 0]] and agent i's Q^i = W'V^i_{t+1}W + C^i_t:

    rows_m = Q^{owner(m)}_{n+1+m, :},  [P a] = S^-1 Y  (S, Y: the control and the state
    columns of the rows),  K = [I; -[P a]],  V^i_t = sym(K'Q^iK);

the adjoint runs it backwards in t (dQ^i = K dV^i K', dK = 2 sum_i Q^i K dV^i,
dY = S^-T d[P a], dS = -dY [P a]', dV^i_{t+1} = W dQ^i W', dW = V^i W (dQ^i + dQ^i')).
"""

from __future__ import annotations

import numpy as np

from madg.solve.kernels.runtime import parallel_kernel


def _lq_record_py(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, VT: np.ndarray, owner: np.ndarray,
    mu: np.ndarray, V: np.ndarray, sol: np.ndarray, ok: np.ndarray,
) -> None:
    """The recursion for every game b, the state Hessians shifted by mu[b].

    Args:
        A: (b, T, n, n), Bm: (b, T, n, M) dynamics; C: (b, T, N, D, D) homogeneous stage
            matrices (D = n + 1 + M); VT: (b, N, n+1, n+1) homogeneous terminal values;
            owner: (M,) each control's agent; mu: (b,) state shifts.
        V: out (b, T+1, N, n+1, n+1) value matrices (shifted); sol: out (b, T, M, n+1)
            [P_t a_t]; ok: out (b,) every step's own-control blocks positive definite.
    """
    nb, T, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    N = C.shape[2]
    n1 = n + 1
    D = n1 + M
    for b in range(nb):
        good = True
        for i in range(N):
            for p in range(n1):
                for q in range(n1):
                    V[b, T, i, p, q] = VT[b, i, p, q]
            for p in range(n):
                V[b, T, i, p, p] += mu[b]
        G = np.empty((n1, D))
        Qf = np.empty((N, D, D))
        S = np.empty((M, M))
        Y = np.empty((M, n1))
        for t in range(T - 1, -1, -1):
            for i in range(N):
                Vi = V[b, t + 1, i]
                # G = V W
                for p in range(n1):
                    for q in range(n):
                        s = 0.0
                        for k in range(n):
                            s += Vi[p, k] * A[b, t, k, q]
                        G[p, q] = s
                    G[p, n] = Vi[p, n]
                    for q in range(M):
                        s = 0.0
                        for k in range(n):
                            s += Vi[p, k] * Bm[b, t, k, q]
                        G[p, n1 + q] = s
                # Qf = W' G + C
                for q in range(D):
                    for p in range(n):
                        s = 0.0
                        for k in range(n):
                            s += A[b, t, k, p] * G[k, q]
                        Qf[i, p, q] = s + C[b, t, i, p, q]
                    Qf[i, n, q] = G[n, q] + C[b, t, i, n, q]
                    for p in range(M):
                        s = 0.0
                        for k in range(n):
                            s += Bm[b, t, k, p] * G[k, q]
                        Qf[i, n1 + p, q] = s + C[b, t, i, n1 + p, q]
                for p in range(n):
                    Qf[i, p, p] += mu[b]
            for m in range(M):
                o = owner[m]
                for q in range(M):
                    S[m, q] = Qf[o, n1 + m, n1 + q]
                for q in range(n1):
                    Y[m, q] = Qf[o, n1 + m, q]
            # own-control blocks positive definite (the solver's well-posedness)
            for i in range(N):
                idx = np.nonzero(owner == i)[0]
                k = idx.shape[0]
                Sb = np.empty((k, k))
                for p in range(k):
                    for q in range(k):
                        Sb[p, q] = 0.5 * (S[idx[p], idx[q]] + S[idx[q], idx[p]])
                for p in range(k):  # Cholesky test
                    for q in range(p + 1):
                        s = Sb[p, q]
                        for r in range(q):
                            s -= Sb[p, r] * Sb[q, r]
                        if p == q:
                            if not (s > 0.0):
                                good = False
                                s = 1.0
                            Sb[p, p] = np.sqrt(s)
                        else:
                            Sb[p, q] = s / Sb[q, q]
            X = np.linalg.solve(S, Y)
            for m in range(M):
                for q in range(n1):
                    sol[b, t, m, q] = X[m, q]
                    if not np.isfinite(X[m, q]):
                        good = False
            # V_t = sym(K' Qf K), K = [I; -X]
            for i in range(N):
                # H = Qf K (D x n1)
                Hm = np.empty((D, n1))
                for p in range(D):
                    for q in range(n1):
                        s = Qf[i, p, q]
                        for m in range(M):
                            s -= Qf[i, p, n1 + m] * X[m, q]
                        Hm[p, q] = s
                for p in range(n1):
                    for q in range(n1):
                        s = Hm[p, q]
                        for m in range(M):
                            s -= X[m, p] * Hm[n1 + m, q]
                        G[p, q] = s
                for p in range(n1):
                    for q in range(n1):
                        V[b, t, i, p, q] = 0.5 * (G[p, q] + G[q, p])
        ok[b] = good


def _lq_adjoint_py(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray, mu: np.ndarray,
    V: np.ndarray, sol: np.ndarray, dsol: np.ndarray,
    dC: np.ndarray, dVT: np.ndarray, dA: np.ndarray, dB: np.ndarray,
) -> None:
    """The adjoint of :func:`_lq_record_py` for seeds dsol (b, T, M, n+1) = [dP da]:
    writes dC (b, T, N, D, D), dVT (b, N, n+1, n+1), dA (b, T, n, n), dB (b, T, n, M)
    (the gradient of the shift is that of the state Hessians: dC's and dVT's blocks)."""
    nb, T, n = A.shape[0], A.shape[1], A.shape[2]
    M = Bm.shape[3]
    N = C.shape[2]
    n1 = n + 1
    D = n1 + M
    for b in range(nb):
        dV = np.zeros((N, n1, n1))  # adjoint of V_t (none for V_0)
        G = np.empty((N, n1, D))
        Qf = np.empty((N, D, D))
        dQ = np.empty((N, D, D))
        S = np.empty((M, M))
        for t in range(T):
            X = sol[b, t]
            # recompute Qf^i = W' V_{t+1} W + C (+ mu on the state block)
            for i in range(N):
                Vi = V[b, t + 1, i]
                for p in range(n1):
                    for q in range(n):
                        s = 0.0
                        for k in range(n):
                            s += Vi[p, k] * A[b, t, k, q]
                        G[i, p, q] = s
                    G[i, p, n] = Vi[p, n]
                    for q in range(M):
                        s = 0.0
                        for k in range(n):
                            s += Vi[p, k] * Bm[b, t, k, q]
                        G[i, p, n1 + q] = s
                for q in range(D):
                    for p in range(n):
                        s = 0.0
                        for k in range(n):
                            s += A[b, t, k, p] * G[i, k, q]
                        Qf[i, p, q] = s + C[b, t, i, p, q]
                    Qf[i, n, q] = G[i, n, q] + C[b, t, i, n, q]
                    for p in range(M):
                        s = 0.0
                        for k in range(n):
                            s += Bm[b, t, k, p] * G[i, k, q]
                        Qf[i, n1 + p, q] = s + C[b, t, i, n1 + p, q]
                for p in range(n):
                    Qf[i, p, p] += mu[b]
            dX = np.empty((M, n1))
            for m in range(M):
                for q in range(n1):
                    dX[m, q] = dsol[b, t, m, q]
            for i in range(N):
                # symmetrised seed, dQ = K dV K', dX -= (2 Qf K dV)[n1:]
                dVs = 0.5 * (dV[i] + dV[i].T)
                KdV = np.empty((D, n1))  # K dVs
                for q in range(n1):
                    for p in range(n1):
                        KdV[p, q] = dVs[p, q]
                    for m in range(M):
                        s = 0.0
                        for r in range(n1):
                            s -= X[m, r] * dVs[r, q]
                        KdV[n1 + m, q] = s
                for p in range(D):
                    for q in range(n1):
                        dQ[i, p, q] = KdV[p, q]
                    for m in range(M):
                        s = 0.0
                        for r in range(n1):
                            s -= KdV[p, r] * X[m, r]
                        dQ[i, p, n1 + m] = s
                # (Qf K dV)[n1 + m, q] = sum_p Qf[n1 + m, p] KdV[p, q]
                for m in range(M):
                    for q in range(n1):
                        s = 0.0
                        for p in range(D):
                            s += Qf[i, n1 + m, p] * KdV[p, q]
                        dX[m, q] -= 2.0 * s
            for m in range(M):
                o = owner[m]
                for q in range(M):
                    S[m, q] = Qf[o, n1 + m, n1 + q]
            dY = np.linalg.solve(np.ascontiguousarray(S.T), dX)  # (M, n1)
            for m in range(M):
                o = owner[m]
                for q in range(n1):
                    dQ[o, n1 + m, q] += dY[m, q]
                for q in range(M):
                    s = 0.0
                    for r in range(n1):
                        s += dY[m, r] * X[q, r]
                    dQ[o, n1 + m, n1 + q] -= s
            # dC = dQ; dV_{t+1} = W dQ W'; dW = V W (dQ + dQ')
            for i in range(N):
                for p in range(D):
                    for q in range(D):
                        dC[b, t, i, p, q] = dQ[i, p, q]
                # E = W dQ (n1 x D): rows k<n: A[k,:] dQ[:n] + B[k,:] dQ[n1:]; row n: dQ[n]
                E = np.empty((n1, D))
                for k in range(n):
                    for q in range(D):
                        s = 0.0
                        for p in range(n):
                            s += A[b, t, k, p] * dQ[i, p, q]
                        for p in range(M):
                            s += Bm[b, t, k, p] * dQ[i, n1 + p, q]
                        E[k, q] = s
                for q in range(D):
                    E[n, q] = dQ[i, n, q]
                for k in range(n1):
                    for r in range(n):
                        s = 0.0
                        for q in range(n):
                            s += E[k, q] * A[b, t, r, q]
                        for q in range(M):
                            s += E[k, n1 + q] * Bm[b, t, r, q]
                        dV[i, k, r] = s
                    dV[i, k, n] = E[k, n]
                # dW[:n, :] = (V W (dQ + dQ'))[:n, :] = G[:n] (dQ + dQ')
                for k in range(n):
                    for q in range(D):
                        if q == n:
                            continue
                        s = 0.0
                        for p in range(D):
                            s += G[i, k, p] * (dQ[i, p, q] + dQ[i, q, p])
                        if q < n:
                            dA[b, t, k, q] += s
                        else:
                            dB[b, t, k, q - n1] += s
        for i in range(N):
            for p in range(n1):
                for q in range(n1):
                    dVT[b, i, p, q] = dV[i, p, q]


_record = parallel_kernel(_lq_record_py)
_adjoint = parallel_kernel(_lq_adjoint_py)


def lq_record(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, VT: np.ndarray, owner: np.ndarray,
    mu: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value matrices V (b, T+1, N, n+1, n+1), solutions [P a] (b, T, M, n+1) and
    well-posedness (b,) of the LQ games (float64 arrays; :func:`_lq_record_py`)."""
    nb, T, n = A.shape[:3]
    N, M = C.shape[2], Bm.shape[3]
    V = np.empty((nb, T + 1, N, n + 1, n + 1))
    sol = np.empty((nb, T, M, n + 1))
    ok = np.empty(nb, dtype=np.bool_)
    _record(A, Bm, C, VT, owner, mu, V, sol, ok, threads=1)
    return V, sol, ok


def lq_adjoint(
    A: np.ndarray, Bm: np.ndarray, C: np.ndarray, owner: np.ndarray, mu: np.ndarray,
    V: np.ndarray, sol: np.ndarray, dsol: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Adjoints (dC, dVT, dA, dB) of the recorded recursion for seeds dsol = [dP da]."""
    nb, T, n = A.shape[:3]
    N, M = C.shape[2], Bm.shape[3]
    dC = np.empty_like(C)
    dVT = np.empty((nb, N, n + 1, n + 1))
    dA = np.zeros_like(A)
    dB = np.zeros_like(Bm)
    _adjoint(A, Bm, C, owner, mu, V, sol, dsol, dC, dVT, dA, dB, threads=1)
    return dC, dVT, dA, dB
