"""Linearize dynamics and quadratize costs along a trajectory with torch autodiff.

Each sample (game b, step t) is independent, so the gradient of a batched callable's
sum is every sample's gradient at once, and one more reverse pass per coordinate gives
every sample's Hessian column (reverse-over-reverse through autograd's C++ engine, which
on the CPU beats ``torch.func.vmap`` over tangents). Built-in feature costs are
differentiated on each feature's own inputs, which keeps the passes few and lets
indefinite pairwise terms be projected onto the PSD cone in closed form. The control
gradient and the state-control cross terms are kept (the prior work dropped them, so its
fixed point was not a stationary point of each agent's cost).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from madg.game.game import Game
from madg.solve.lq import LQGame


def batched_jacobian(f: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor]:
    """Value (S, k) and Jacobian (S, k, d) of a sample-wise map f: (S, d) -> (S, k).

    Samples are independent, so d(sum_s f_j(z_s))/dz gives row j of every sample's
    Jacobian at once: k reverse passes through autograd's C++ engine (cheaper on the CPU
    than ``torch.func.vmap`` over tangents, whose batching rules run per op in Python)."""
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        val = f(zz)
        rows = [
            torch.autograd.grad(
                val[:, j].sum(), zz, retain_graph=j < val.shape[1] - 1, allow_unused=True
            )[0]
            for j in range(val.shape[1])
        ]
    rows = [torch.zeros_like(z) if r is None else r for r in rows]
    return val.detach(), torch.stack(rows, dim=1)


def _hessian_columns(
    f: Callable[[Tensor], Tensor], z: Tensor, cols_idx: Sequence[int]
) -> tuple[Tensor, list[Tensor]]:
    """Gradient (S, d) and the Hessian columns (S, d) for ``cols_idx``, reverse-over-reverse
    (samples are independent, so one pass per coordinate serves the whole batch)."""
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(f(zz).sum(), zz, create_graph=True)
        cols = []
        for k, c in enumerate(cols_idx):
            if not g.requires_grad:  # f is affine: zero Hessian
                cols.append(torch.zeros_like(z))
                continue
            (col,) = torch.autograd.grad(
                g[:, c].sum(), zz, retain_graph=k < len(cols_idx) - 1, allow_unused=True
            )
            cols.append(torch.zeros_like(z) if col is None else col)
    return g.detach(), cols


def batched_gradient_hessian(f: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor]:
    """Gradient (S, d) and Hessian (S, d, d) of a sample-wise scalar map f: (S, d) -> (S,)."""
    g, cols = _hessian_columns(f, z, range(z.shape[1]))
    hess = torch.stack(cols, dim=-1)
    return g, 0.5 * (hess + hess.transpose(-1, -2))


def _runs(idx: Sequence[int]) -> list[tuple[int, slice]]:
    """Contiguous runs of sorted indices as (position in idx, slice of values)."""
    out, start = [], 0
    for k in range(1, len(idx) + 1):
        if k == len(idx) or idx[k] != idx[k - 1] + 1:
            out.append((start, slice(idx[start], idx[k - 1] + 1)))
            start = k
    return out


def _flat_params(
    game: Game, i: int, b: int, steps: int, offset: int = 0, time_major: bool = False
) -> dict[str, Tensor]:
    """Agent i's parameters for ``steps`` consecutive steps, flattened to (b * steps, ...)
    (sample s = b' * steps + t, or with ``time_major`` s = t * b + b')."""
    out = {}
    for k, v in game.params[i].items():
        if k in game.time_varying:
            v = v[:, offset : offset + steps]
            v = v.expand(b, *v.shape[1:])
        else:
            v = v.unsqueeze(1).expand(b, steps, *v.shape[1:])
        if time_major:
            v = v.transpose(0, 1)
        out[k] = v.reshape(b * steps, *v.shape[2:])
    return out


def _time_major_samples(v: Tensor) -> Tensor:
    """(B, T, ...) -> (T * B, ...) with sample s = t * B + b."""
    return v.transpose(0, 1).reshape(v.shape[0] * v.shape[1], *v.shape[2:])


def _agent_jacobians(dyn: Any, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """df/dx (S, n_i, n_i) and df/du (S, n_i, m_i): closed form where the model provides
    ``jacobians``, else autograd."""
    jac = getattr(dyn, "jacobians", None)
    if jac is not None:
        return jac(x, u)
    ni = x.shape[-1]

    def f(w: Tensor) -> Tensor:
        return dyn(w[:, :ni], w[:, ni:])

    _, J = batched_jacobian(f, torch.cat([x, u], dim=-1))
    return J[:, :, :ni], J[:, :, ni:]


def linearize_dynamics(game: Game, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """A (B, T, n, n) and B (B, T, n, M) of the joint dynamics at states x (B, T, n)
    and controls u (B, T, M); agents' dynamics are independent, so A and B are
    block-structured (agents sharing one model are differentiated in one call).

    The results are views of time-major storage (T, B, ...), the layout the LQ solver's
    backward pass reads step by step."""
    b, T, n = x.shape
    M = u.shape[-1]
    S = b * T
    A = x.new_zeros(T, b, n, n)
    Bm = x.new_zeros(T, b, n, M)
    xf, uf = _time_major_samples(x), _time_major_samples(u)
    Af, Bf = A.view(S, n, n), Bm.view(S, n, M)
    shared = game._shared_dynamics
    if shared is not None:
        N, ni = game.num_agents, game.state_dims[0]
        Ja, Jb = _agent_jacobians(shared, xf.reshape(S * N, ni), uf.reshape(S * N, -1))
        Ja, Jb = Ja.reshape(S, N, ni, ni), Jb.reshape(S, N, ni, -1)
        for i, (xs, us) in enumerate(zip(game.state_slices, game.control_slices, strict=True)):
            Af[:, xs, xs] = Ja[:, i]
            Bf[:, xs, us] = Jb[:, i]
    else:
        for agent, xs, us in zip(
            game.agents, game.state_slices, game.control_slices, strict=True
        ):
            Ja, Jb = _agent_jacobians(agent.dynamics, xf[:, xs], uf[:, us])
            Af[:, xs, xs] = Ja
            Bf[:, xs, us] = Jb
    return A.transpose(0, 1), Bm.transpose(0, 1)


def _compiled_linearize(
    game: Game, x: Tensor
) -> tuple[Tensor, Tensor, Tensor, tuple[np.ndarray, np.ndarray]] | None:
    """:func:`linearize_dynamics` at the states x (B, T+1, n) in the compiled kernel when
    every agent has a built-in model (double integrator or unicycle; their Jacobians do
    not depend on the control): A, B (batch-first views of time-major storage), (B,)
    whether each game's are finite, and the entries of A and B that can be nonzero.
    None where the kernel does not apply."""
    from madg.solve import _kernels as kn

    described = kn.builtin_dynamics(game)
    if described is None:
        return None
    models = described[0].tolist()
    b, T1, n = x.shape
    M = game.control_dim
    A, Bm = x.new_empty(T1 - 1, b, n, n), x.new_empty(T1 - 1, b, n, M)
    a_pat, b_pat = np.zeros((n, n), dtype=bool), np.zeros((n, M), dtype=bool)
    for m, xs, us in zip(models, game.state_slices, game.control_slices, strict=True):
        o, c = xs.start, us.start
        a_pat[np.arange(o, o + 4), np.arange(o, o + 4)] = True
        a_pat[o : o + 2, o + 2 : o + 4] = True if m == kn.UNICYCLE else np.eye(2, dtype=bool)
        b_pat[o + 2, c] = b_pat[o + 3, c + 1] = True
    kn.set_threads(torch.get_num_threads())
    finite = kn.linearize_builtin(x.contiguous().numpy(), *described, A.numpy(), Bm.numpy())
    return A.transpose(0, 1), Bm.transpose(0, 1), torch.from_numpy(finite), (a_pat, b_pat)


def _psd2(h: Tensor) -> Tensor:
    """Closed-form projection of symmetric 2x2 matrices (..., 2, 2) onto the PSD cone."""
    a, b, c = h[..., 0, 0], h[..., 0, 1], h[..., 1, 1]
    m = 0.5 * (a + c)
    rad = torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    lo, hi = m - rad, m + rad
    eye = torch.eye(2, dtype=h.dtype, device=h.device)
    # h+ = lambda_+ (h - lambda_- I) / (lambda_+ - lambda_-) when the signs differ.
    top = (hi / torch.clamp(2 * rad, min=1e-300))[..., None, None] * (h - lo[..., None, None] * eye)
    out = torch.where((hi <= 0)[..., None, None], torch.zeros_like(h), top)
    return torch.where((lo >= 0)[..., None, None], h, out)


def _as_index(ins: Sequence[int]) -> slice | list[int]:
    """A slice for contiguous indices (a strided view), else the list."""
    if all(b == a + 1 for a, b in zip(ins, ins[1:], strict=False)):
        return slice(ins[0], ins[-1] + 1)
    return list(ins)


def _add_at(out: Tensor, v: Tensor, rows: Sequence[int], cols: Sequence[int] | None = None) -> None:
    """out[rows] += v (or out[rows, cols] += v), in place, on leading coordinate axes."""
    r = _as_index(rows)
    if cols is None:
        if isinstance(r, slice):
            out[r] += v
        else:
            for j, k in enumerate(rows):
                out[k] += v[j]
        return
    c = _as_index(cols)
    if isinstance(r, slice) and isinstance(c, slice):
        out[r, c] += v
        return
    for j, k in enumerate(rows):
        for jj, kk in enumerate(cols):
            out[k, kk] += v[j, jj]


def _is_structured(cost: object) -> bool:
    """A FeatureCost whose features all declare their inputs (local) or are pairwise."""
    from madg.game.costs import FeatureCost

    return isinstance(cost, FeatureCost) and all(
        hasattr(f, "inputs") or (hasattr(f, "pair") and hasattr(f, "others")) for f in cost.features
    )


class _Target:
    """Where a cost's derivatives over z = (x, u) are added, in place: sample-last views
    of a Hessian (D, D, *lead) and of one or two gradients (D, *lead) (a homogeneous
    matrix holds the gradient in its row and its column). With ``shift`` = n, the
    coordinates k >= n of z sit at k + 1 (the homogeneous layout (x, 1, u)).

    ``mask`` (D, D), when given, records every entry written (the expansion's sparsity
    pattern: the solver zeroes, checks and reads only those entries)."""

    def __init__(
        self,
        hess: Tensor,
        grads: Sequence[Tensor],
        shift: int | None,
        mask: np.ndarray | None = None,
    ) -> None:
        self.hess, self.grads, self.shift, self.mask = hess, list(grads), shift, mask

    def map(self, ins: Sequence[int]) -> list[int]:
        if self.shift is None:
            return list(ins)
        return [k + 1 if k >= self.shift else k for k in ins]

    def touch(self, rows: Sequence[int] | slice, cols: Sequence[int] | slice) -> None:
        """Record that the Hessian entries rows x cols (homogeneous indices) are written."""
        if self.mask is None:
            return
        if isinstance(rows, slice) and isinstance(cols, slice):
            self.mask[rows, cols] = True
            return
        r = np.arange(self.mask.shape[0])[rows] if isinstance(rows, slice) else np.asarray(rows)
        c = np.arange(self.mask.shape[1])[cols] if isinstance(cols, slice) else np.asarray(cols)
        self.mask[np.ix_(r, c)] = True

    def touch_grad(self, idx: Sequence[int] | slice) -> None:
        """Record that the gradient entries idx (homogeneous indices) are written."""
        if self.mask is not None and self.shift is not None:
            self.touch(idx, [self.shift])
            self.touch([self.shift], idx)

    def add_grad(self, v: Tensor, ins: Sequence[int]) -> None:
        idx = self.map(ins)
        self.touch_grad(idx)
        for g in self.grads:
            _add_at(g, v, idx)

    def add_hess(self, v: Tensor, rows: Sequence[int], cols: Sequence[int]) -> None:
        r, c = self.map(rows), self.map(cols)
        self.touch(r, c)
        _add_at(self.hess, v, r, c)


def _structured_expansion(
    cost: object,
    x: Tensor,
    u: Tensor | None,
    t: Tensor,
    params: dict[str, Tensor],
    convexify: bool,
    target: _Target,
    lead: tuple[int, ...],
) -> None:
    """Add the gradient and Hessian over z = (x, u) of a structured FeatureCost into
    ``target``, whose sample axes are ``lead`` (S = prod(lead) samples).

    Features with closed-form derivatives (every built-in one) are not differentiated
    at all; others by autodiff on their own inputs: local features on the union of their
    input coordinates, pairwise features on the relative positions delta_j = p_i - p_j
    (their Hessian in (p_i, p_j) is [[h, -h], [-h, h]]). With ``convexify`` the local
    block is projected onto the PSD cone (skipped when every local feature is convex and
    its weight non-negative) and each pair's 2x2 h in closed form, so the sum is PSD
    with no eigendecomposition of the full Hessian (a batched eigh costs ~6 us a matrix)."""
    from madg.game.costs import FeatureCost

    assert isinstance(cost, FeatureCost)
    n = x.shape[-1]
    z = x if u is None else torch.cat([x, u], dim=-1)
    w = params["weights"]
    nl = len(lead)

    def shaped(v: Tensor) -> Tensor:
        """(S, *rest) -> (*rest, *lead): coordinates first, like the targets."""
        k = v.ndim - 1
        v = v.reshape(*lead, *v.shape[1:])
        return v.permute(*range(nl, nl + k), *range(nl))

    if u is None and not cost.terminal:
        return
    local = [(k, f) for k, f in enumerate(cost.features) if hasattr(f, "inputs")]
    pairs = [(k, f) for k, f in enumerate(cost.features) if not hasattr(f, "inputs")]
    if u is None:  # control features vanish at the terminal step
        local = [(k, f) for k, f in local if all(c < n for c in f.inputs(n))]
    if local:
        coords = sorted({c for _, f in local for c in f.inputs(n)})
        convex = all(getattr(f, "convex", False) for _, f in local) and bool(
            (w[:, [k for k, _ in local]] >= 0).all()
        )
        xx, uu = z[:, :n], (None if u is None else z[:, n:])
        if all(hasattr(f, "derivatives") for _, f in local):
            closed = [(k, f.inputs(n), *f.derivatives(xx, uu, t, params)) for k, f in local]  # type: ignore[attr-defined]
            for k, ins, g, _ in closed:  # exact gradients straight into place
                target.add_grad(shaped(w[:, k].unsqueeze(-1) * g), ins)
            if not convexify or convex:
                # Convex: each Hessian straight into place, no block to project.
                for k, ins, _, h in closed:
                    target.add_hess(shaped(w[:, k, None, None] * h), ins, ins)
                local = []
            else:
                pos = {c: j for j, c in enumerate(coords)}
                block = z.new_zeros(z.shape[0], len(coords), len(coords))
                blk = block.movedim((-2, -1), (0, 1))
                for k, ins, _, h in closed:
                    loc = tuple(pos[c] for c in ins)
                    _add_at(blk, (w[:, k, None, None] * h).movedim((-2, -1), (0, 1)), loc, loc)
        else:

            def f_loc(zz: Tensor) -> Tensor:
                xz, uz = zz[:, :n], (None if u is None else zz[:, n:])
                return sum(w[:, k] * f(xz, uz, t, params) for k, f in local)  # type: ignore[return-value]

            gval, cols = _hessian_columns(f_loc, z, coords)
            target.add_grad(shaped(gval), range(z.shape[1]))
            idx = torch.tensor(coords, device=z.device)
            block = torch.stack(cols, dim=-1).index_select(1, idx)  # (S, k, k)
            block = 0.5 * (block + block.transpose(-1, -2))
    if local:
        if convexify and not convex:
            block = _project_psd(block, 0.0)
        block = shaped(block)  # (k, k, *lead)
        mapped = target.map(coords)
        runs = _runs(mapped)
        for ra, sa in runs:
            for rb, sb in runs:
                la, lb = sa.stop - sa.start, sb.stop - sb.start
                target.touch(sa, sb)
                target.hess[sa, sb] += block[ra : ra + la, rb : rb + lb]
    for k, f in pairs:
        pf: Any = f
        p0 = pf.position[0]
        assert pf.position[1] == p0 + 1, "pairwise features need (x, y) adjacent"
        others = [o[0] for o in pf.others]
        delta = x[:, p0 : p0 + 2].unsqueeze(1) - torch.stack(
            [x[:, o : o + 2] for o in others], dim=1
        )  # (S, J, 2)
        wk = w[:, k]

        def f_pair(dl: Tensor, f: object = f, wk: Tensor = wk) -> Tensor:
            return wk * f.pair(dl, params).sum(-1)  # type: ignore[attr-defined]

        if hasattr(pf, "pair_derivatives"):
            gd, h = pf.pair_derivatives(delta, params)
            gd = wk[:, None, None] * gd
            h = wk[:, None, None, None] * h
        else:
            # Pairs are independent, so the Hessian in delta is block-diagonal over j and
            # two passes (one per planar axis, all pairs at once) give every 2x2 block.
            with torch.enable_grad():
                dl = delta.detach().requires_grad_(True)
                (gd,) = torch.autograd.grad(f_pair(dl).sum(), dl, create_graph=True)
                h0 = torch.autograd.grad(gd[..., 0].sum(), dl, retain_graph=True)[0]
                h1 = torch.autograd.grad(gd[..., 1].sum(), dl)[0]
            gd = gd.detach()
            h = torch.stack([h0, h1], dim=-1)  # (S, J, 2, 2)
            h = 0.5 * (h + h.transpose(-1, -2))
        if convexify:
            h = _psd2(h)
        gd, h = shaped(gd), shaped(h)  # (J, 2, *lead), (J, 2, 2, *lead)
        # Positions are state coordinates (< n): the same in both layouts.
        ps = slice(p0, p0 + 2)
        hs = target.hess
        target.touch_grad(ps)
        target.touch(ps, ps)
        for g in target.grads:
            g[ps] += gd.sum(0)
        hs[ps, ps] += h.sum(0)
        for j, o in enumerate(others):
            os_ = slice(o, o + 2)
            target.touch_grad(os_)
            for s_ in ((ps, os_), (os_, ps), (os_, os_)):
                target.touch(*s_)
            for g in target.grads:
                g[os_] -= gd[j]
            hs[ps, os_] -= h[j]
            hs[os_, ps] -= h[j]
            hs[os_, os_] += h[j]


def _stage_storage(x: Tensor, T: int, N: int, D: int) -> Tensor:
    """Zeroed homogeneous stage matrices C~ (B, T, N, D, D) as a view of storage laid out
    (T, N, D, D, B), games innermost: each block a feature writes is contiguous runs over
    the games (a batch-first layout makes each write a strided walk over the whole
    tensor), and each step is one contiguous slab that
    :func:`madg.solve.lq.solve_lq_game` reads in place."""
    return x.new_zeros(T, N, D, D, x.shape[0]).permute(4, 0, 1, 2, 3)


class StageWorkspace:
    """Stage storage reused by the successive expansions of one solve.

    The dense stage matrices are mostly structural zeros (a feature touches only its own
    coordinates), so zeroing fresh storage for every expansion (69 MB at 500 two-agent
    games) costs more than the expansion's own writes. A workspace keeps one buffer,
    all zero except the entries the last expansion wrote (its pattern), and resets only
    those before handing out the next (T, N, D, D, B) view, whatever its batch size.

    The view handed out is valid until the next :meth:`take`: an expansion made in a
    workspace must be used (solved) before the next one is made.
    """

    def __init__(self) -> None:
        self._flat: Tensor | None = None
        self._dirty: tuple[Tensor, Tensor] | None = None

    def take(self, x: Tensor, T: int, N: int, D: int) -> Tensor:
        """A zeroed (B, T, N, D, D) stage view like :func:`_stage_storage`'s."""
        b = x.shape[0]
        numel = T * N * D * D * b
        flat = self._flat
        if flat is None or flat.numel() < numel or flat.dtype != x.dtype or (
            flat.device != x.device
        ):
            self._flat = flat = x.new_zeros(numel)
        elif self._dirty is not None:
            view, idx = self._dirty
            view.index_fill_(1, idx, 0.0)
        self._dirty = None
        return flat[:numel].view(T, N, D, D, b).permute(4, 0, 1, 2, 3)

    def written(self, C: Tensor, pattern: np.ndarray) -> None:
        """Record the entries (N, D, D) written into the view C (B, T, N, D, D)."""
        b, T, N, D = C.shape[0], C.shape[1], C.shape[2], C.shape[3]
        view = C.permute(1, 2, 3, 4, 0).view(T, N * D * D, b)
        idx = torch.from_numpy(np.flatnonzero(pattern)).to(C.device)
        self._dirty = (view, idx)


def _quadratize(
    game: Game,
    x: Tensor,
    u: Tensor,
    convexify: bool,
    workspace: StageWorkspace | None = None,
) -> tuple[Tensor, Tensor, Tensor, np.ndarray]:
    """Every agent's stage costs as homogeneous matrices C~ (B, T, N, D, D) over
    z~ = (x, 1, u) (see :func:`madg.solve.lq.homogeneous_stage`), the terminal
    Q_T (B, N, n, n), l_T (B, N, n) and the pattern (N, D, D) of the entries of C~
    written (all others are zero); details in :func:`quadratize_costs`."""
    b, T1, n = x.shape
    T = T1 - 1
    M = u.shape[-1]
    N = game.num_agents
    d = n + M
    D = d + 1
    C = _stage_storage(x, T, N, D) if workspace is None else workspace.take(x, T, N, D)
    pattern = np.zeros((N, d + 1, d + 1), dtype=bool)
    C_sl = C.permute(2, 3, 4, 1, 0)  # (N, D, D, T, b): coordinates first
    Q_T = x.new_zeros(b, N, n, n)
    l_T = x.new_zeros(b, N, n)
    if _compiled(x) and _compiled_features(game, x, u, convexify, C, Q_T, l_T, pattern):
        return C, Q_T, l_T, pattern
    # Samples in time-major order s = t * b + b', matching the storage.
    z = _time_major_samples(torch.cat([x[:, :T], u], dim=-1))
    t_run = torch.arange(T, device=x.device, dtype=x.dtype).repeat_interleave(b)
    xT = x[:, T]
    t_end = torch.full((b,), float(T), device=x.device, dtype=x.dtype)
    for i, agent in enumerate(game.agents):
        cost = agent.cost
        p_run = _flat_params(game, i, b, T, time_major=True)
        p_end = _flat_params(game, i, b, 1, offset=T)
        run = _Target(C_sl[i], (C_sl[i, n], C_sl[i, :, n]), shift=n, mask=pattern[i])
        end = _Target(Q_T[:, i].permute(1, 2, 0), (l_T[:, i].permute(1, 0),), shift=None)
        if _is_structured(cost):
            _structured_expansion(cost, z[:, :n], z[:, n:], t_run, p_run, convexify, run,
                                  (T, b))
            _structured_expansion(cost, xT, None, t_end, p_end, convexify, end, (b,))
            continue

        def run_cost(w: Tensor, cost: Any = cost, p: dict[str, Tensor] = p_run) -> Tensor:
            return cost(w[:, :n], w[:, n:], t_run, p)

        def end_cost(w: Tensor, cost: Any = cost, p: dict[str, Tensor] = p_end) -> Tensor:
            return cost(w, None, t_end, p)

        quadratize = getattr(cost, "quadratize", None)
        if quadratize is not None:  # the cost's own exact expansion (e.g. a learned cost)
            g, h = quadratize(z[:, :n], z[:, n:], t_run, p_run)
            gT, hT = quadratize(xT, None, t_end, p_end)
        else:
            g, h = batched_gradient_hessian(run_cost, z)
            gT, hT = batched_gradient_hessian(end_cost, xT)
        if convexify:
            us = game.control_slices[i]
            own = slice(n + us.start, n + us.stop)
            h[:, :n, :n] = _project_psd(h[:, :n, :n], 0.0)
            h[:, own, own] = _project_psd(h[:, own, own], 0.0)
            hT = _project_psd(hT, 0.0)
        all_z = range(d)
        run.add_grad(g.reshape(T, b, d).permute(2, 0, 1), all_z)
        run.add_hess(h.reshape(T, b, d, d).permute(2, 3, 0, 1), all_z, all_z)
        Q_T[:, i], l_T[:, i] = hT, gT
    return C, Q_T, l_T, pattern


def quadratize_costs(
    game: Game, x: Tensor, u: Tensor, convexify: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Second-order expansion of every agent's cost along (x (B, T+1, n), u (B, T, M)).

    Returns the stage Hessians C (B, T, N, d, d) and gradients c (B, T, N, d) over
    z = (x, u), d = n + M, and the terminal Q_T (B, N, n, n), l_T (B, N, n).
    With ``convexify``, Hessians are made PSD (exact gradients): structured feature
    costs per feature (:func:`_structured_expansion`), any other cost by an eigenvalue
    clip of its state block and own-control block. (The solver keeps the expansion in
    homogeneous form, :func:`_quadratize`; this is its (x, u) reading.)
    """
    Ch, Q_T, l_T, _ = _quadratize(game, x, u, convexify)
    n = x.shape[-1]
    D = Ch.shape[-1]
    zi = torch.tensor([k for k in range(D) if k != n], device=x.device)
    C = Ch.index_select(-1, zi).index_select(-2, zi)
    return C, Ch[..., zi, n], Q_T, l_T


def _project_psd(M_: Tensor, floor: float) -> Tensor:
    """Eigenvalue-clip symmetric matrices (..., d, d) to >= floor, only where needed."""
    d = M_.shape[-1]
    flat = M_.reshape(-1, d, d)
    eye = torch.eye(d, dtype=M_.dtype, device=M_.device)
    # A shifted Cholesky is a cheap test of lambda_min > floor - tol; the tolerance lets
    # exactly singular PSD blocks (costs independent of some coordinates) pass.
    tol = 1e-9 * (1.0 + flat.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
    _, info = torch.linalg.cholesky_ex(flat - (floor - tol)[:, None, None] * eye)
    bad = torch.nonzero(info != 0).flatten()
    if bad.numel() == 0:
        return M_
    sub = flat.index_select(0, bad)
    w, V = torch.linalg.eigh(sub)
    fixed = (V * w.clamp(min=floor).unsqueeze(-2)) @ V.transpose(-1, -2)
    out = flat.clone()
    out.index_copy_(0, bad, fixed)
    return out.reshape(M_.shape)


def _lq_from_stage(
    A: Tensor,
    Bm: Tensor,
    C: Tensor,
    Q_T: Tensor,
    l_T: Tensor,
    control_dims: tuple[int, ...],
    pattern: np.ndarray | None = None,
) -> LQGame:
    """The LQ game whose stage costs are the homogeneous matrices C (B, T, N, D, D),
    zero outside ``pattern`` (N, D, D) when one is given."""
    n = A.shape[-1]
    return LQGame.trusted(
        A=A,
        B=Bm,
        Q=C[..., :n, :n],
        l=C[..., :n, n],
        R=C[..., n + 1 :, n + 1 :],
        H=C[..., n + 1 :, :n],
        r=C[..., n + 1 :, n],
        Q_T=Q_T,
        l_T=l_T,
        control_dims=control_dims,
        stage=C,
        pattern=pattern,
    )


def _param_over_time(game: Game, i: int, name: str, b: int, T1: int) -> Tensor:
    """Agent i's parameter ``name`` as (b, T+1, ...) (time-varying ones sliced, the
    others repeated over time)."""
    v = game.params[i][name]
    if name in game.time_varying:
        v = v[:, :T1]
    else:
        v = v.unsqueeze(1).expand(v.shape[0], T1, *v.shape[1:])
    return v.expand(b, *v.shape[1:])


def _compiled_features(
    game: Game,
    x: Tensor,
    u: Tensor,
    convexify: bool,
    C: Tensor,
    Q_T: Tensor,
    l_T: Tensor,
    pattern: np.ndarray,
) -> bool:
    """Expand every agent's cost in the compiled kernel when all are built-in feature
    costs (:mod:`madg.game.costs`) the kernel knows; False (nothing written) otherwise,
    and the caller expands in torch. The kernel writes what the torch expansion writes,
    per feature in closed form; the local features must have non-negative weights
    (they are convex then; the torch path projects other local blocks)."""
    from madg.game import costs as fc
    from madg.solve import _kernels as kn

    b, T1, n = x.shape
    local: list[tuple[list[int], float, Tensor, Tensor]] = []
    pairs: list[tuple[list[int], tuple[float, float, float], Tensor, Tensor]] = []
    terminal = []
    zero4 = x.new_zeros(b, T1, 4)
    for i, agent in enumerate(game.agents):
        cost = agent.cost
        if not isinstance(cost, fc.FeatureCost):
            return False
        terminal.append(cost.terminal)
        w_all = game.params[i]["weights"]
        for k, feature in enumerate(cost.features):
            f: Any = feature
            w = w_all[:, k].expand(b)
            kind = type(f)  # exact types: a subclass may change the feature
            if kind in (fc.InverseDistance, fc.Collision):
                if f.position[1] != f.position[0] + 1 or any(o[1] != o[0] + 1 for o in f.others):
                    return False
                if kind is fc.Collision:
                    code, flt = kn.COLLISION, (0.0, f.scale, f.power)
                    rad = game.params[i]["radius"].expand(b)
                else:
                    code, flt, rad = kn.INVERSE_DISTANCE, (f.eps, 0.0, 0.0), w * 0.0
                pairs.append(([i, code, f.position[0], len(f.others)] + [o[0] for o in f.others],
                              flt, w, rad))
                continue
            if kind in (fc.GoalDistance, fc.GoalQuadratic):
                ins, off = list(f.position), _param_over_time(game, i, "goal", b, T1)
            elif kind is fc.ReferenceTracking:
                ins, off = list(f.state), _param_over_time(game, i, "reference", b, T1)
            elif kind in (fc.AccelerationNorm, fc.ControlEffort):
                ins, off = [n + c for c in f.control], zero4
            elif kind is fc.Speed:
                ins, off = list(f.velocity), zero4
            else:
                return False
            if len(ins) > 4 or off.shape[-1] < len(ins):
                return False
            if bool((w < 0).any()):
                # Concave terms need the local block's projection (torch path); the
                # same game then expands the same way with and without convexify.
                return False
            smooth = kind in (fc.GoalDistance, fc.AccelerationNorm)
            off4 = torch.cat([off[..., : len(ins)], zero4[..., len(ins) :]], dim=-1)
            local.append(([i, kn.SMOOTH_NORM if smooth else kn.SQUARED, len(ins), *ins],
                          float(getattr(f, "eps", 0.0)) if smooth else 0.0, off4, w))
    Jmax = max([len(p[0]) - 4 for p in pairs], default=0)
    loc_int = np.zeros((len(local), 7), dtype=np.int64)
    for r, (row, *_rest) in enumerate(local):
        loc_int[r, : len(row)] = row
    pair_int = np.zeros((len(pairs), 4 + Jmax), dtype=np.int64)
    for r, (row, *_rest) in enumerate(pairs):
        pair_int[r, : len(row)] = row

    def stack(vs: list[Tensor], dim: int, shape: tuple[int, ...]) -> np.ndarray:
        return (torch.stack(vs, dim=dim).contiguous() if vs else x.new_zeros(shape)).numpy()

    kn.set_threads(torch.get_num_threads())
    kn.expand_features(
        x.contiguous().numpy(),
        u.contiguous().numpy(),
        loc_int,
        np.asarray([q[1] for q in local], dtype=np.float64),
        stack([q[2] for q in local], 2, (b, T1, 0, 4)),
        stack([q[3] for q in local], 1, (b, 0)),
        pair_int,
        np.asarray([q[1] for q in pairs], dtype=np.float64).reshape(len(pairs), 3),
        stack([q[2] for q in pairs], 1, (b, 0)),
        stack([q[3] for q in pairs], 1, (b, 0)),
        np.asarray(terminal, dtype=np.bool_),
        convexify,
        C.permute(1, 2, 3, 4, 0).numpy(),
        Q_T.numpy(),
        l_T.numpy(),
    )
    # The stage entries written (homogeneous indices: controls at k + 1).
    for row, *_rest in local:
        i, k = row[0], row[2]
        zi = [c + 1 if c >= n else c for c in row[3 : 3 + k]]
        pattern[i][np.ix_(zi, zi)] = True
        pattern[i][zi, n] = pattern[i][n, zi] = True
    for row, *_rest in pairs:
        i, p0 = row[0], row[2]
        for o in row[4:]:
            zi = [p0, p0 + 1, o, o + 1]
            pattern[i][np.ix_(zi, zi)] = True
            pattern[i][zi, n] = pattern[i][n, zi] = True
    return True


def _compiled(x: Tensor) -> bool:
    """Whether the compiled helpers serve tensors like x (float64 CPU, no autograd)."""
    from madg.solve._kernels import serves

    return serves(x)


def expand_game(
    game: Game,
    x: Tensor,
    u: Tensor,
    convexify: bool = True,
    control_floor: float = 0.0,
    workspace: StageWorkspace | None = None,
) -> tuple[LQGame, Tensor]:
    """The LQ game in deviation coordinates (dx, du) around the trajectory (x, u),
    with Hessians made PSD per :func:`quadratize_costs` when ``convexify`` and
    ``control_floor`` added to the diagonal of each agent's own-control Hessian.

    Returns the LQ game and a (B,) mask of games whose expansion was not finite; those
    games are replaced by a benign placeholder (zero costs, identity control Hessians)
    so the batch stays finite, and the caller must treat them as failed. With a
    ``workspace`` the stage matrices live in its buffer (valid until its next use).
    """
    compiled = _compiled_linearize(game, x) if _compiled(x) else None
    if compiled is None:
        A, Bm = linearize_dynamics(game, x[:, :-1], u)
    else:
        A, Bm, dyn_finite, dyn_structure = compiled
    C, Q_T, l_T, pattern = _quadratize(game, x, u, convexify, workspace)
    n, D = x.shape[-1], C.shape[-1]
    b, T, N = C.shape[0], C.shape[1], C.shape[2]
    # Every agent's control diagonal is written below (placeholder, control floor).
    ctrl = np.arange(n + 1, D)
    pattern[:, ctrl, ctrl] = True
    bad = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for p in (Q_T, l_T):
        # NaN and inf survive a sum, so one reduction per tensor finds them.
        bad |= ~torch.isfinite(p.sum(dim=tuple(range(1, p.ndim))))
    # The stage storage (T, N, D, D, B): only the written entries can be non-finite
    # (the rest are zero), so only those are checked.
    flat = C.permute(1, 2, 3, 4, 0).view(T, N * D * D, b)
    rows = np.flatnonzero(pattern)
    dyn_patterns = None
    if _compiled(x):
        from madg.solve import _kernels

        bad |= ~torch.from_numpy(_kernels.finite_rows(flat.numpy(), rows))
        if compiled is not None:
            bad |= ~dyn_finite
            dyn_patterns = list(dyn_structure)
        else:
            # A and B are views of time-major storage (T, B, ...): one pass finds their
            # non-finite games and their nonzero entries (which the LQ pass skips).
            dyn_patterns = []
            for p in (A, Bm):
                pt = p.transpose(0, 1)
                fin, nz = _kernels.scan_time_major(pt.reshape(T, b, -1).numpy())
                bad |= ~torch.from_numpy(fin)
                dyn_patterns.append(nz.reshape(pt.shape[-2:]))
    else:
        for p in (A, Bm):
            bad |= ~torch.isfinite(p.sum(dim=tuple(range(1, p.ndim))))
        idx = torch.from_numpy(rows).to(x.device)
        bad |= ~torch.isfinite(flat.index_select(1, idx).sum((0, 1)))
    if workspace is not None:
        workspace.written(C, pattern)
    if bad.any():
        # Placeholder games in place (the storage layout is kept).
        for p in (A, Bm, C, Q_T, l_T):
            p[bad] = 0.0
        eye = torch.eye(D - n - 1, dtype=C.dtype, device=C.device)
        C[..., n + 1 :, n + 1 :] += bad.to(C.dtype).view(-1, 1, 1, 1, 1) * eye
    if control_floor > 0:
        for i, us in enumerate(game.control_slices):
            for k in range(n + 1 + us.start, n + 1 + us.stop):
                C[:, :, i, k, k] += control_floor
    lq = _lq_from_stage(A, Bm, C, Q_T, l_T, game.control_dims, pattern)
    if dyn_patterns is not None and not bool(bad.any()):
        # (Placeholder games are zeroed, so the patterns stay valid; recomputed if any.)
        lq.__dict__["_dyn_patterns"] = tuple(dyn_patterns)
    return lq, bad


def shift_regularize(lq: LQGame, mu: Tensor) -> LQGame:
    """Levenberg-Marquardt shift: each agent's state Hessians (stage and terminal) + mu_b I
    for game b. Gradients are untouched, so a fixed point of the iteration still
    satisfies every agent's first-order conditions."""
    from madg.solve.lq import homogeneous_stage

    C = homogeneous_stage(lq).clone()
    n = lq.Q.shape[-1]
    eye_n = torch.eye(n, dtype=C.dtype, device=C.device)
    C[..., :n, :n] += mu.view(-1, 1, 1, 1, 1) * eye_n
    Q_T = lq.Q_T + mu.view(-1, 1, 1, 1) * eye_n
    pattern = lq.__dict__.get("_pattern")
    if pattern is not None:
        pattern = pattern.copy()
        pattern[:, np.arange(n), np.arange(n)] = True
    return _lq_from_stage(lq.A, lq.B, C, Q_T, lq.l_T, lq.control_dims, pattern)
