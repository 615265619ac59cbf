"""Expansion of structured feature costs (:class:`madg.game.costs.FeatureCost`) per
feature, on each feature's own inputs.

Features with closed-form derivatives (every built-in one) are not differentiated at
all; others by autodiff on their own inputs. This keeps the passes few and lets
indefinite pairwise terms be projected onto the PSD cone in closed form (no
eigendecomposition of the full Hessian).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from madg.errors import InvalidValueError
from madg.game.costs import FeatureCost
from madg.solve.derivatives import hessian_columns
from madg.solve.regularize import project_psd, project_psd2


def index_runs(idx: Sequence[int]) -> list[tuple[int, slice]]:
    """Contiguous runs of sorted indices as (position in idx, slice of values)."""
    out, start = [], 0
    for k in range(1, len(idx) + 1):
        if k == len(idx) or idx[k] != idx[k - 1] + 1:
            out.append((start, slice(idx[start], idx[k - 1] + 1)))
            start = k
    return out


def as_index(ins: Sequence[int]) -> slice | list[int]:
    """A slice for contiguous indices (a strided view), else the list."""
    if all(b == a + 1 for a, b in zip(ins, ins[1:], strict=False)):
        return slice(ins[0], ins[-1] + 1)
    return list(ins)


def add_at(out: Tensor, v: Tensor, rows: Sequence[int], cols: Sequence[int] | None = None) -> None:
    """out[rows] += v (or out[rows, cols] += v), in place, on leading coordinate axes."""
    r = as_index(rows)
    if cols is None:
        if isinstance(r, slice):
            out[r] += v
        else:
            for j, k in enumerate(rows):
                out[k] += v[j]
        return
    c = as_index(cols)
    if isinstance(r, slice) and isinstance(c, slice):
        out[r, c] += v
        return
    for j, k in enumerate(rows):
        for jj, kk in enumerate(cols):
            out[k, kk] += v[j, jj]


def is_structured(cost: object) -> bool:
    """A FeatureCost whose features all declare their inputs (local) or are pairwise."""
    return isinstance(cost, FeatureCost) and all(
        hasattr(f, "inputs") or (hasattr(f, "pair") and hasattr(f, "others")) for f in cost.features
    )


class ExpansionTarget:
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
            add_at(g, v, idx)

    def add_hess(self, v: Tensor, rows: Sequence[int], cols: Sequence[int]) -> None:
        r, c = self.map(rows), self.map(cols)
        self.touch(r, c)
        add_at(self.hess, v, r, c)


def structured_expansion(
    cost: object,
    x: Tensor,
    u: Tensor | None,
    t: Tensor,
    params: dict[str, Tensor],
    convexify: bool,
    target: ExpansionTarget,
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
            closed: list[tuple[int, Sequence[int], Tensor, Tensor]] = []
            for k, f in local:
                g_k, h_k = f.derivatives(xx, uu, t, params)  # type: ignore[attr-defined]
                closed.append((k, f.inputs(n), g_k, h_k))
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
                    add_at(blk, (w[:, k, None, None] * h).movedim((-2, -1), (0, 1)), loc, loc)
        else:

            def f_loc(zz: Tensor) -> Tensor:
                xz, uz = zz[:, :n], (None if u is None else zz[:, n:])
                return sum(w[:, k] * f(xz, uz, t, params) for k, f in local)  # type: ignore[return-value]

            gval, cols = hessian_columns(f_loc, z, coords)
            target.add_grad(shaped(gval), range(z.shape[1]))
            idx = torch.tensor(coords, device=z.device)
            block = torch.stack(cols, dim=-1).index_select(1, idx)  # (S, k, k)
            block = 0.5 * (block + block.transpose(-1, -2))
    if local:
        if convexify and not convex:
            block = project_psd(block, 0.0)
        block = shaped(block)  # (k, k, *lead)
        mapped = target.map(coords)
        runs = index_runs(mapped)
        for ra, sa in runs:
            for rb, sb in runs:
                la, lb = sa.stop - sa.start, sb.stop - sb.start
                target.touch(sa, sb)
                target.hess[sa, sb] += block[ra : ra + la, rb : rb + lb]
    for k, f in pairs:
        pf: Any = f
        p0 = pf.position[0]
        if pf.position[1] != p0 + 1:
            raise InvalidValueError(
                f"pairwise feature {pf.name!r} needs adjacent (x, y) position indices, got "
                f"{tuple(pf.position)}"
            )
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
            h = project_psd2(h)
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
