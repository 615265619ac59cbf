"""Batched derivatives by torch autodiff of sample-wise maps.

Each sample is independent, so the gradient of a batched callable's sum is every
sample's gradient at once, and one more reverse pass per coordinate gives every
sample's Hessian column (reverse-over-reverse through autograd's C++ engine, which on
the CPU beats ``torch.func.vmap`` over tangents).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor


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


def hessian_columns(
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
    g, cols = hessian_columns(f, z, range(z.shape[1]))
    hess = torch.stack(cols, dim=-1)
    return g, 0.5 * (hess + hess.transpose(-1, -2))
