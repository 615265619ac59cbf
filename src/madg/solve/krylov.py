"""The adjoint's linear solve for the implicit gradient (:mod:`madg.solve.implicit`):
(I - dF/dz)' w = g by batched GMRES or by the Neumann series.

:func:`batched_gmres` solves A_b x_b = r_b for many independent linear systems at once,
each game b with its own Krylov basis, Hessenberg matrix and Givens rotations, given only
the batched product v -> (A_b v_b)_b (one call per iteration for the whole batch; here one
batched vector-Jacobian product). It is GMRES(m) of Saad & Schultz (SIAM J. Sci. Stat.
Comput. 7, 1986): Arnoldi with modified Gram-Schmidt, the least-squares problem
min |beta e_1 - H y| kept triangular by Givens rotations, whose last rotated entry is the
residual norm; restarted every ``restart`` products. A game stops when its residual
estimate is at most its ``atol``; from then on its basis vectors are zero and its
Hessenberg columns the identity, so its solution no longer moves while the others go on
(the product still runs on the whole batch).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from madg.solve.implicit import AdjointSettings


@dataclass(frozen=True)
class KrylovResult:
    """The solution of a batch of linear systems and how it was reached."""

    solution: Tensor
    """(B, d) the approximate solutions x_b."""
    residual: Tensor
    """(B,) each system's residual norm |r_b - A_b x_b| (the GMRES estimate, exact in
    exact arithmetic; the true residual at each restart)."""
    converged: Tensor
    """(B,) bool: the residual reached ``atol``."""
    finite: Tensor
    """(B,) bool: every product of the system stayed finite (else its solution is the
    one of the last restart before the first non-finite product)."""
    products: int
    """Calls of the product (each on the whole batch)."""
    products_per_system: Tensor
    """(B,) int: products each system needed until it stopped."""


def batched_gmres(
    matvec: Callable[[Tensor], Tensor],
    rhs: Tensor,
    atol: Tensor,
    max_products: int,
    restart: int = 60,
) -> KrylovResult:
    """Solve A_b x_b = rhs_b (rhs (B, d)) by GMRES from x = 0, per system until
    |rhs_b - A_b x_b| <= atol_b (B,) or ``max_products`` products of ``matvec`` (a (B, d)
    -> (B, d) batched, linear, row-wise map: row b of its output depends only on row b
    of its input)."""
    B, d = rhs.shape
    tiny = torch.finfo(rhs.dtype).tiny
    x = torch.zeros_like(rhs)
    r = rhs
    res = r.norm(dim=1)
    done = res <= atol
    finite = torch.isfinite(rhs).all(1)
    done = done | ~finite
    r = torch.where(finite[:, None], r, torch.zeros_like(r))
    used = torch.zeros(B, dtype=torch.long, device=rhs.device)
    products = 0
    while products < max_products and not bool(done.all()):
        m = min(restart, max_products - products)
        beta = r.norm(dim=1)
        V = rhs.new_zeros(m + 1, B, d)
        V[0] = torch.where(done[:, None], 0.0, r / beta.clamp(min=tiny)[:, None])
        H = rhs.new_zeros(B, m + 1, m)
        cs = rhs.new_zeros(B, m)
        sn = rhs.new_zeros(B, m)
        s = rhs.new_zeros(B, m + 1)
        s[:, 0] = torch.where(done, 0.0, beta)
        active = ~done
        k = 0
        for j in range(m):
            w = matvec(V[j])
            products += 1
            used += active.long()
            bad = active & ~torch.isfinite(w).all(1)
            finite = finite & ~bad
            frozen = ~active | bad
            w = torch.where(frozen[:, None], 0.0, w)
            for i in range(j + 1):  # modified Gram-Schmidt
                h = (w * V[i]).sum(1)
                H[:, i, j] = h
                w = w - h[:, None] * V[i]
            hn = w.norm(dim=1)
            H[:, j + 1, j] = hn
            V[j + 1] = torch.where((frozen | (hn <= tiny))[:, None], 0.0,
                                   w / hn.clamp(min=tiny)[:, None])
            for i in range(j):  # the earlier rotations on the new column
                hi, hi1 = H[:, i, j].clone(), H[:, i + 1, j].clone()
                H[:, i, j] = cs[:, i] * hi + sn[:, i] * hi1
                H[:, i + 1, j] = -sn[:, i] * hi + cs[:, i] * hi1
            a, bb = H[:, j, j], H[:, j + 1, j]
            den = torch.hypot(a, bb)
            ok = den > tiny
            c = torch.where(ok, a / den.clamp(min=tiny), torch.ones_like(a))
            sj = torch.where(ok, bb / den.clamp(min=tiny), torch.zeros_like(a))
            ej = torch.zeros(m + 1, dtype=rhs.dtype, device=rhs.device)
            ej[j] = 1.0
            diag = torch.where(ok, den, torch.ones_like(den))
            col = H[:, :, j].clone()
            col[:, j], col[:, j + 1] = diag, 0.0
            H[:, :, j] = torch.where(frozen[:, None], ej, col)
            c = torch.where(frozen, torch.ones_like(c), c)
            sj = torch.where(frozen, torch.zeros_like(sj), sj)
            cs[:, j], sn[:, j] = c, sj
            s[:, j + 1] = -sj * s[:, j]
            s[:, j] = c * s[:, j]
            est = s[:, j + 1].abs()
            res = torch.where(active & ~bad, est, res)
            active = active & ~bad & (est > atol)
            V[j + 1] = torch.where(active[:, None], V[j + 1], 0.0)
            k = j + 1
            if not bool(active.any()):
                break
        y = torch.linalg.solve_triangular(H[:, :k, :k], s[:, :k, None], upper=True)[..., 0]
        x_new = x + torch.einsum("kbd,bk->bd", V[:k], y)
        x = torch.where(finite[:, None], x_new, x)
        done = done | ~finite | (res <= atol)
        if products < max_products and not bool(done.all()):
            ax = matvec(x)  # the true residual to restart from
            products += 1
            used += (~done).long()
            r = rhs - ax
            bad = ~done & ~torch.isfinite(r).all(1)
            finite = finite & ~bad
            r = torch.where(finite[:, None], r, torch.zeros_like(r))
            res = torch.where(done, res, r.norm(dim=1))
            done = done | ~finite | (res <= atol)
    return KrylovResult(solution=x, residual=res, converged=finite & (res <= atol),
                        finite=finite, products=products, products_per_system=used)


@dataclass(frozen=True)
class AdjointStats:
    """What one backward pass's adjoint solve did (appended to the ``stats`` list given to
    :func:`solve_game_differentiable`)."""

    method: str
    products: int
    """Vector-Jacobian products through F, all of them (the batch's, each on all games)."""
    products_per_game: Tensor
    """(B,) products each game needed until its solve stopped."""
    residual: Tensor
    """(B,) |g - (I - dF/dz)' w| / |g| at the end (GMRES: its estimate; fixed point: the
    relative inf-norm of the last update)."""
    converged: Tensor
    """(B,) bool: the game's solve reached the tolerance."""


def solve_adjoint(
    first: Tensor, g: Tensor, jvp: Callable[[Tensor], Tensor], adjoint: AdjointSettings
) -> tuple[Tensor, AdjointStats]:
    """delta with w = g + delta solving (I - J')w = g, given first = J'g and the batched
    product jvp(v) = J'v: GMRES on (I - J') delta = J'g, or the rest of the Neumann series
    delta = sum_{k>=1} J'^k g. Games whose products do not stay finite get delta = 0 (the
    one-step gradient)."""
    if adjoint.tolerance is None:
        raise ValueError("solve_adjoint needs a resolved tolerance (AdjointSettings.resolved)")
    tol = adjoint.tolerance
    gnorm = g.norm(dim=1)
    b = g.shape[0]
    finite = torch.isfinite(first).all(1)
    first = torch.where(finite[:, None], first, torch.zeros_like(first))
    if adjoint.method == "gmres":
        out = batched_gmres(lambda v: v - jvp(v), first,
                            tol * gnorm, adjoint.iterations, adjoint.restart)
        delta = torch.where((finite & out.finite)[:, None], out.solution,
                            torch.zeros_like(out.solution))
        stats = AdjointStats("gmres", out.products + 1, out.products_per_system + 1,
                             out.residual / gnorm.clamp(min=1e-300), out.converged)
        return delta, stats
    scale = g.abs().amax(1).clamp(min=1e-300)
    v, delta = first, first.clone()
    step = v.abs().amax(1) / scale
    used = torch.ones(b, dtype=torch.long)
    products = 1
    for _ in range(adjoint.iterations - 1 if adjoint.iterations else 0):
        if float(step.max()) <= tol:
            break
        v = jvp(v)
        products += 1
        used += (step > tol).long()
        ok = torch.isfinite(v).all(1)
        finite = finite & ok
        v = torch.where(ok[:, None], v, torch.zeros_like(v))
        delta = delta + v
        step = v.abs().amax(1) / scale
    delta = torch.where(finite[:, None], delta, torch.zeros_like(delta))
    stats = AdjointStats("fixed_point", products, used, step,
                         finite & (step <= tol))
    return delta, stats
