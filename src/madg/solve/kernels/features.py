"""The built-in feature costs, compiled: their expansion into the stage matrices
(:func:`expand_costs`) and the finiteness check of the stage entries written
(:func:`finite_stage`).

What the kernel needs to know about a feature is declared by the feature's class
(:mod:`madg.game.costs`): ``kernel_code`` (which closed form), its input coordinates
(``inputs``), the parameter its residual subtracts (``kernel_offset``), and for the
pairwise features ``kernel_constants()`` and ``kernel_radius``.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import torch
from torch import Tensor

from madg.game.costs import FeatureCost, FeatureForm
from madg.solve.kernels.runtime import parallel_kernel, serves, thread_count

SQUARED, SMOOTH_NORM = int(FeatureForm.SQUARED), int(FeatureForm.SMOOTH_NORM)
INVERSE_DISTANCE, COLLISION = int(FeatureForm.INVERSE_DISTANCE), int(FeatureForm.COLLISION)
"""Feature codes of :func:`expand_features` (the built-in feature costs)."""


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



@numba.njit(cache=True, nogil=True, inline="always")
def _offset(X: np.ndarray, t: int, p0: int, o: int) -> tuple[float, float, float]:
    """The offset (dx, dy) of the positions at coordinates p0 and o of X[t] and its
    length r (floored at 1e-6, so a pair's derivatives stay finite at coincidence)."""
    dx = X[t, p0] - X[t, o]
    dy = X[t, p0 + 1] - X[t, o + 1]
    return dx, dy, np.sqrt(dx * dx + dy * dy + 1e-12)


@numba.njit(cache=True, nogil=True)
def add_features(
    X: np.ndarray,
    U: np.ndarray,
    t: int,
    last: bool,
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
    tgt: np.ndarray,
    lane: int,
    d: np.ndarray,
    zi: np.ndarray,
    g: np.ndarray,
    h: np.ndarray,
) -> None:
    """One game's step t of :func:`_expand_features_py`: its features' gradients and
    Hessians added into tgt[:, :, :, lane] (N, D, D, lanes) over the homogeneous
    (x, 1, u), the gradient into its row and its column. At the final step (``last``)
    only the state features of agents with terminal costs count (then tgt's column n
    holds l_T and its state block Q_T).

    Args:
        X: (T+1, n) the game's states; U: (T, M) its controls.
        loc_off: (T+1, F, 4), loc_w: (F,), pair_w, pair_rad: (P,): the game's
            parameters (the other arguments as in :func:`_expand_features_py`).
        d, zi, g, h: work arrays (4,), (4,) int, (4,), (4, 4).
    """
    n = X.shape[1]
    F = loc_int.shape[0]
    P = pair_int.shape[0]
    for f in range(F):
        i, code, k = loc_int[f, 0], loc_int[f, 1], loc_int[f, 2]
        has_u = False
        for j in range(k):
            c = loc_int[f, 3 + j]
            if c >= n:
                has_u = True
        if last and (has_u or not terminal[i]):
            continue
        w = loc_w[f]
        for j in range(k):
            c = loc_int[f, 3 + j]
            v = U[t, c - n] if c >= n else X[t, c]
            d[j] = v - loc_off[t, f, j]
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
        for j in range(k):
            tgt[i, zi[j], n, lane] += g[j]
            tgt[i, n, zi[j], lane] += g[j]
            for j2 in range(k):
                tgt[i, zi[j], zi[j2], lane] += h[j, j2]
    for p in range(P):
        i, code, p0, J = pair_int[p, 0], pair_int[p, 1], pair_int[p, 2], pair_int[p, 3]
        if last and not terminal[i]:
            continue
        w = pair_w[p]
        for q in range(J):
            o = pair_int[p, 4 + q]
            dx, dy, r = _offset(X, t, p0, o)
            if code == INVERSE_DISTANCE:
                iv = 1.0 / (r + pair_flt[p, 0])
                f1 = -iv * iv
                f2 = 2.0 * iv * iv * iv
            else:
                sc, pw = pair_flt[p, 1], pair_flt[p, 2]
                raw = sc * (r - 2.0 * pair_rad[p]) + 1.0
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
            tgt[i, p0, n, lane] += g0
            tgt[i, n, p0, lane] += g0
            tgt[i, p0 + 1, n, lane] += g1
            tgt[i, n, p0 + 1, lane] += g1
            tgt[i, o, n, lane] -= g0
            tgt[i, n, o, lane] -= g0
            tgt[i, o + 1, n, lane] -= g1
            tgt[i, n, o + 1, lane] -= g1
            for (ra, rb, sg) in ((p0, p0, 1.0), (p0, o, -1.0), (o, p0, -1.0), (o, o, 1.0)):
                tgt[i, ra, rb, lane] += sg * h00
                tgt[i, ra, rb + 1, lane] += sg * h01
                tgt[i, ra + 1, rb, lane] += sg * h01
                tgt[i, ra + 1, rb + 1, lane] += sg * h11


@numba.njit(cache=True, nogil=True)
def feature_work() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The work arrays d, zi, g, h of :func:`add_features`."""
    return np.empty(4), np.empty(4, dtype=np.int64), np.empty(4), np.empty((4, 4))


# Inlined where it is called (numba's IR inlining): a call passing the description's
# arrays costs each array's reference counting, ~8 % of the fused kernel at 2 agents.
@numba.njit(cache=True, nogil=True, inline="always")
def add_game_features(
    X: np.ndarray,
    U: np.ndarray,
    t: int,
    last: bool,
    costs: tuple[np.ndarray, ...],
    b: int,
    convexify: bool,
    tgt: np.ndarray,
    lane: int,
    work: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """:func:`add_features` of game b of the description ``costs`` (the 9 arrays
    ``loc_int`` .. ``terminal`` of :func:`_expand_features_py`, parameters batch-first):
    X (T+1, n), U (T, M) are that game's; ``work`` is :func:`feature_work`'s."""
    loc_int, loc_eps, loc_off, loc_w, pair_int, pair_flt, pair_w, pair_rad, terminal = costs
    d, zi, g, h = work
    add_features(X, U, t, last, loc_int, loc_eps, loc_off[b], loc_w[b], pair_int, pair_flt,
                 pair_w[b], pair_rad[b], terminal, convexify, tgt, lane, d, zi, g, h)


def _expand_features_py(
    X: np.ndarray,
    U: np.ndarray,
    costs: tuple[np.ndarray, ...],
    convexify: bool,
    C: np.ndarray,
    Q_T: np.ndarray,
    l_T: np.ndarray,
) -> None:
    """Gradients and Hessians of built-in feature costs, added into the homogeneous
    stage matrices (as :func:`madg.solve.structured.structured_expansion` does).

    Args:
        X: (B, T+1, n) states; U: (B, T, M) controls.
        costs: the description (:func:`describe_costs`), the 9 arrays:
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
    N = Q_T.shape[1]
    # Steps in parallel, games innermost: consecutive games write consecutive entries of
    # C (its games-innermost layout), and no two steps write the same entry.
    for step in numba.prange(T1):
        # One call with the argument types the fused kernel passes (a signed step, a
        # runtime flag and lane): literal True / False / 0 and the parallel build's
        # unsigned index each made numba compile add_features once more.
        t = int(np.int64(step))
        work = feature_work()
        last = t == T
        end = np.zeros((N, n + 1, n + 1, 1))
        for b in range(Bsz):
            tgt = end if last else C[t]
            lane = 0 if last else b
            add_game_features(X[b], U[b], t, last, costs, b, convexify, tgt, lane, work)
            if last:
                for i in range(N):
                    for r in range(n):
                        l_T[b, i, r] += end[i, r, n, 0]
                        for c in range(n):
                            Q_T[b, i, r, c] += end[i, r, c, 0]
                    for r in range(n + 1):
                        for c in range(n + 1):
                            end[i, r, c, 0] = 0.0


expand_features = parallel_kernel(_expand_features_py)


@numba.njit(cache=True, nogil=True)
def _feature_costs(X: np.ndarray, U: np.ndarray, t: int, last: bool, loc_int: np.ndarray,
                   loc_eps: np.ndarray, loc_off: np.ndarray, loc_w: np.ndarray,
                   pair_int: np.ndarray, pair_flt: np.ndarray, pair_w: np.ndarray,
                   pair_rad: np.ndarray, terminal: np.ndarray, out: np.ndarray) -> None:
    """out (N,) += each agent's cost at step t of one game (the values whose derivatives
    :func:`add_features` adds; at the final step only the state features of agents with
    terminal costs)."""
    n = X.shape[1]
    for f in range(loc_int.shape[0]):
        i, code, k = loc_int[f, 0], loc_int[f, 1], loc_int[f, 2]
        has_u = False
        for j in range(k):
            if loc_int[f, 3 + j] >= n:
                has_u = True
        if last and (has_u or not terminal[i]):
            continue
        s2 = 0.0
        for j in range(k):
            c = loc_int[f, 3 + j]
            d = (U[t, c - n] if c >= n else X[t, c]) - loc_off[t, f, j]
            s2 += d * d
        out[i] += loc_w[f] * (s2 if code == SQUARED else np.sqrt(s2 + loc_eps[f]))
    for p in range(pair_int.shape[0]):
        i, code, p0, J = pair_int[p, 0], pair_int[p, 1], pair_int[p, 2], pair_int[p, 3]
        if last and not terminal[i]:
            continue
        v = 0.0
        for q in range(J):
            r = _offset(X, t, p0, pair_int[p, 4 + q])[2]
            if code == INVERSE_DISTANCE:
                v += 1.0 / (r + pair_flt[p, 0])
            else:
                base = max(pair_flt[p, 1] * (r - 2.0 * pair_rad[p]) + 1.0, 1e-3)
                v += base ** (-pair_flt[p, 2])
        out[i] += pair_w[p] * v


def _total_costs_py(X: np.ndarray, U: np.ndarray, costs: tuple[np.ndarray, ...],
                    out: np.ndarray) -> None:
    """out (B, N) <- each agent's total cost along X (B, T+1, n), U (B, T, M) of the
    games of the description ``costs`` (:func:`describe_costs`)."""
    loc_int, loc_eps, loc_off, loc_w, pair_int, pair_flt, pair_w, pair_rad, terminal = costs
    T = U.shape[1]
    for b in numba.prange(X.shape[0]):
        for i in range(out.shape[1]):
            out[b, i] = 0.0
        for t in range(T + 1):
            _feature_costs(X[b], U[b], t, t == T, loc_int, loc_eps, loc_off[b], loc_w[b],
                           pair_int, pair_flt, pair_w[b], pair_rad[b], terminal, out[b])


compiled_total_costs = parallel_kernel(_total_costs_py)


def finite_stage(flat: Tensor, rows: np.ndarray) -> Tensor | None:
    """(b,) whether the rows ``rows`` of the stage storage flat (T, K, b) are finite in
    each game; None where the kernels do not serve the tensor."""
    if not serves(flat):
        return None
    return torch.from_numpy(finite_rows(flat.numpy(), rows))


def _param_over_time(game: Any, i: int, name: str, b: int, T1: int) -> Tensor:
    """Agent i's parameter ``name`` as (b, T+1, ...) (time-varying ones sliced, the
    others repeated over time)."""
    v = game.params[i][name]
    if name in game.time_varying:
        v = v[:, :T1]
    else:
        v = v.unsqueeze(1).expand(v.shape[0], T1, *v.shape[1:])
    return v.expand(b, *v.shape[1:])


def _known(feature: object) -> FeatureForm | None:
    """The kernel's form of a feature whose class declares ``kernel_code`` itself (a
    subclass, which may change the feature, does not inherit it)."""
    code = vars(type(feature)).get("kernel_code")
    return None if code is None else FeatureForm(code)


def describe_costs(game: Any, x: Tensor) -> tuple[tuple[np.ndarray, ...], np.ndarray] | None:
    """The kernels' description of every agent's cost for the games of the states x
    (B, T+1, n): the arguments ``loc_int`` .. ``terminal`` of :func:`_expand_features_py`
    (a tuple of 9 arrays, the parameters batch-first over the B games) and the pattern
    (N, D, D) of the stage entries the expansion writes; None where the kernel does not
    serve (see :func:`expand_costs`)."""
    if not serves(x, *(v for p in game.params for v in p.values())):
        return None
    b, T1, n = x.shape
    local: list[tuple[list[int], float, Tensor, Tensor]] = []
    pairs: list[tuple[list[int], tuple[float, float, float], Tensor, Tensor]] = []
    terminal = []
    zero4 = x.new_zeros(b, T1, 4)
    for i, agent in enumerate(game.agents):
        cost = agent.cost
        if not isinstance(cost, FeatureCost):
            return None
        terminal.append(cost.terminal)
        w_all = game.params[i]["weights"]
        for k, feature in enumerate(cost.features):
            f: Any = feature
            w = w_all[:, k].expand(b)
            form = _known(f)
            if form is None:
                return None
            if form in (FeatureForm.INVERSE_DISTANCE, FeatureForm.COLLISION):
                if f.position[1] != f.position[0] + 1 or any(o[1] != o[0] + 1 for o in f.others):
                    return None
                radius = f.kernel_radius
                rad = w * 0.0 if radius is None else game.params[i][radius].expand(b)
                pairs.append(([i, int(form), f.position[0], len(f.others)]
                              + [o[0] for o in f.others], f.kernel_constants(), w, rad))
                continue
            ins = list(f.inputs(n))
            offset = f.kernel_offset
            off = zero4 if offset is None else _param_over_time(game, i, offset, b, T1)
            if len(ins) > 4 or off.shape[-1] < len(ins):
                return None
            if bool((w < 0).any()):
                # Concave terms need the local block's projection (torch path); the
                # same game then expands the same way with and without convexify.
                return None
            smooth = form is FeatureForm.SMOOTH_NORM
            off4 = torch.cat([off[..., : len(ins)], zero4[..., len(ins) :]], dim=-1)
            local.append(([i, int(form), len(ins), *ins],
                          float(f.eps) if smooth else 0.0, off4, w))
    Jmax = max([len(p[0]) - 4 for p in pairs], default=0)
    loc_int = np.zeros((len(local), 7), dtype=np.int64)
    for r, (row, *_rest) in enumerate(local):
        loc_int[r, : len(row)] = row
    pair_int = np.zeros((len(pairs), 4 + Jmax), dtype=np.int64)
    for r, (row, *_rest) in enumerate(pairs):
        pair_int[r, : len(row)] = row

    def stack(vs: list[Tensor], dim: int, shape: tuple[int, ...]) -> np.ndarray:
        return (torch.stack(vs, dim=dim).contiguous() if vs else x.new_zeros(shape)).numpy()

    arrays = (
        loc_int,
        np.asarray([q[1] for q in local], dtype=np.float64),
        stack([q[2] for q in local], 2, (b, T1, 0, 4)),
        stack([q[3] for q in local], 1, (b, 0)),
        pair_int,
        np.asarray([q[1] for q in pairs], dtype=np.float64).reshape(len(pairs), 3),
        stack([q[2] for q in pairs], 1, (b, 0)),
        stack([q[3] for q in pairs], 1, (b, 0)),
        np.asarray(terminal, dtype=np.bool_),
    )
    # The stage entries written (homogeneous indices: controls at k + 1).
    D = n + 1 + game.control_dim
    pattern = np.zeros((game.num_agents, D, D), dtype=bool)
    blocks = [(row[0], [c + 1 if c >= n else c for c in row[3 : 3 + row[2]]])
              for row, *_rest in local]
    blocks += [(row[0], [row[2], row[2] + 1, o, o + 1]) for row, *_rest in pairs
               for o in row[4:]]
    for i, zi in blocks:  # at most 4 x 4 entries a block: scalar writes beat np.ix_
        pi = pattern[i]
        for r in zi:
            pi[r, n] = pi[n, r] = True
            for c in zi:
                pi[r, c] = True
    return arrays, pattern


def expand_costs(
    game: Any,
    x: Tensor,
    u: Tensor,
    convexify: bool,
    C: Tensor,
    Q_T: Tensor,
    l_T: Tensor,
) -> np.ndarray | None:
    """Expand every agent's cost in the compiled kernel, adding into the stage storage C
    (B, T, N, D, D) and the terminal Q_T (B, N, n, n), l_T (B, N, n); returns the
    pattern (N, D, D) of the stage entries written. None (nothing written) where the
    kernel does not serve: tensors that are not float64 CPU tensors outside autograd, or
    a cost that is not a :class:`FeatureCost` of features the kernel knows. The kernel
    writes what the torch expansion writes, per feature in closed form; the local
    features must have non-negative weights (they are convex then; the torch path
    projects other local blocks)."""
    if not serves(u):
        return None
    described = describe_costs(game, x)
    if described is None:
        return None
    arrays, pattern = described
    expand_features(
        x.contiguous().numpy(),
        u.contiguous().numpy(),
        arrays,
        convexify,
        C.permute(1, 2, 3, 4, 0).numpy(),
        Q_T.numpy(),
        l_T.numpy(),
        threads=thread_count(),
    )
    return pattern
