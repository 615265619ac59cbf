"""madg.solve.scatter: the column scatter whose backward gathers, against index_add and
by gradcheck (first and second order, float64)."""

from __future__ import annotations

import torch

from madg.solve.scatter import scatter_columns


def test_scatter_columns_equals_index_add_and_its_gradients_check():
    g = torch.Generator().manual_seed(0)
    vals = torch.randn(7, 5, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([3, 0, 3, 8, 1])  # a repeated column adds up
    out = scatter_columns(vals, idx, 9)
    torch.testing.assert_close(out, torch.zeros(7, 9, dtype=torch.float64).index_add(1, idx, vals))
    assert float((out[:, 3] - vals[:, 0] - vals[:, 2]).detach().abs().max()) < 1e-15
    assert torch.autograd.gradcheck(lambda v: scatter_columns(v, idx, 9), (vals,))
    assert torch.autograd.gradgradcheck(lambda v: scatter_columns(v, idx, 9) ** 2, (vals,))
    # a gradient that is not contiguous (a column slice) is gathered the same way
    wide = torch.randn(7, 18, generator=g, dtype=torch.float64)[:, ::2]
    (gv,) = torch.autograd.grad(scatter_columns(vals, idx, 9), vals, wide)
    torch.testing.assert_close(gv, wide[:, idx])
