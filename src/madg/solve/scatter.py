"""Sums of values at column positions, out of place, with a backward pass that gathers
(the expansion's blocks, :mod:`madg.solve.differentiable`).

``zeros(S, size).index_add(1, idx, vals)`` is the forward; autograd's backward of
``index_add`` is an ``index_select`` of the incoming gradient's columns, which on the
CPU runs at ~5 ns an entry (5 ms for the 30,000 x 32 entries of 500 crossing games'
state Hessians, a third of the expansion's backward per product of the implicit
gradient), and first copies a gradient that is not contiguous. ``torch.gather`` does the
same selection in ~2 ms. The backward is written in differentiable torch operations, so
gradients of gradients still work.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class _ScatterColumns(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, vals: Tensor, idx: Tensor, size: int) -> Tensor:
        ctx.save_for_backward(idx)
        return vals.new_zeros(vals.shape[0], size).index_add(1, idx, vals)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None]:
        (idx,) = ctx.saved_tensors
        return torch.gather(grad, 1, idx.expand(grad.shape[0], -1)), None, None


def scatter_columns(vals: Tensor, idx: Tensor, size: int) -> Tensor:
    """(S, size): sum_k vals[:, k] added at column idx[k] of zeros (vals (S, K), idx (K,)
    long; repeated columns add up)."""
    return _ScatterColumns.apply(vals, idx, size)
