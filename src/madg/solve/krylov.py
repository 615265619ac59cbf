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
(the product still runs on the whole batch). A product may also return a payload, any
other map linear and row-wise in v (here the pull-back to per-game parameters); the
solution's payload is then combined from the basis vectors' with the solution's own
coefficients, without a product of the solution.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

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
    payload: list[Tensor]
    """With a matvec that also returns a payload (``payload=True``): the payloads'
    combination that makes the solution, sum_k y_bk p_k(b) over the basis vectors v_k
    (each payload (B, ...) linear in v, row b depending on v_b only): the payload of the
    solution itself, without a product of it. Else empty."""


def batched_gmres(
    matvec: Callable[[Tensor], Any],
    rhs: Tensor,
    atol: Tensor,
    max_products: int,
    restart: int = 60,
    payload: bool = False,
) -> KrylovResult:
    """Solve A_b x_b = rhs_b (rhs (B, d)) by GMRES from x = 0, per system until
    |rhs_b - A_b x_b| <= atol_b (B,) or ``max_products`` products of ``matvec`` (a (B, d)
    -> (B, d) batched, linear, row-wise map: row b of its output depends only on row b
    of its input). With ``payload``, matvec(v) returns (A v, [p_1(v), ...]), each p_j a
    (B, ...) map linear and row-wise in v, and the result's ``payload`` is [p_j(x)]
    (:attr:`KrylovResult.payload`)."""
    if not payload:
        plain = matvec

        def matvec(v: Tensor) -> tuple[Tensor, list[Tensor]]:
            return plain(v), []

    B, d = rhs.shape
    xp: list[Tensor] | None = None  # the payload of x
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
        # the basis, a vector a product (a (m + 1, B, d) block zeroed ahead costs its page
        # faults whether or not the products fill it: 90 MB at 500 crossing games)
        V = [torch.where(done[:, None], 0.0, r / beta.clamp(min=tiny)[:, None])]
        H = rhs.new_zeros(B, m + 1, m)
        cs = rhs.new_zeros(B, m)
        sn = rhs.new_zeros(B, m)
        s = rhs.new_zeros(B, m + 1)
        s[:, 0] = torch.where(done, 0.0, beta)
        active = ~done
        k = 0
        pays: list[list[Tensor]] = []
        for j in range(m):
            w, pj = matvec(V[j])
            pays.append(pj)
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
            V.append(torch.where((frozen | (hn <= tiny))[:, None], 0.0,
                                 w / hn.clamp(min=tiny)[:, None]))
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
        x_new = x + sum(V[i] * y[:, i, None] for i in range(k))
        x = torch.where(finite[:, None], x_new, x)
        if payload:
            step = [sum(pays[i][q] * y[:, i].view(-1, *([1] * (pays[i][q].ndim - 1)))
                        for i in range(k)) for q in range(len(pays[0]))]
            if xp is None:
                xp = [torch.zeros_like(p) for p in pays[0]]
            xp = [torch.where(finite.view(-1, *([1] * (a.ndim - 1))), a + st, a)
                  for a, st in zip(xp, step, strict=True)]
        done = done | ~finite | (res <= atol)
        if products < max_products and not bool(done.all()):
            ax, _ = matvec(x)  # the true residual to restart from
            products += 1
            used += (~done).long()
            r = rhs - ax
            bad = ~done & ~torch.isfinite(r).all(1)
            finite = finite & ~bad
            r = torch.where(finite[:, None], r, torch.zeros_like(r))
            res = torch.where(done, res, r.norm(dim=1))
            done = done | ~finite | (res <= atol)
    return KrylovResult(solution=x, residual=res, converged=finite & (res <= atol),
                        finite=finite, products=products, products_per_system=used,
                        payload=xp or [])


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
    delta, stats, _ = _solve_adjoint(first, g, jvp, adjoint, payload=False)
    return delta, stats


def solve_adjoint_with_payload(
    first: Tensor, g: Tensor, jvp: Callable[[Tensor], tuple[Tensor, list[Tensor]]],
    adjoint: AdjointSettings,
) -> tuple[Tensor, AdjointStats, list[Tensor]]:
    """:func:`solve_adjoint` by GMRES whose product also returns a payload linear and
    row-wise in v (jvp(v) = (J'v, [p_j(v)])): also returns [p_j(delta)], combined from the
    basis vectors' payloads (:attr:`KrylovResult.payload`; empty: delta = 0), so that no
    product of delta itself is needed."""
    if adjoint.method != "gmres":
        raise ValueError("a payload needs the GMRES adjoint")
    return _solve_adjoint(first, g, jvp, adjoint, payload=True)


def _solve_adjoint(
    first: Tensor, g: Tensor, jvp: Callable[[Tensor], Any], adjoint: AdjointSettings,
    payload: bool,
) -> tuple[Tensor, AdjointStats, list[Tensor]]:
    if adjoint.tolerance is None:
        raise ValueError("solve_adjoint needs a resolved tolerance (AdjointSettings.resolved)")
    tol = adjoint.tolerance
    gnorm = g.norm(dim=1)
    b = g.shape[0]
    finite = torch.isfinite(first).all(1)
    first = torch.where(finite[:, None], first, torch.zeros_like(first))
    if adjoint.method == "gmres":
        if payload:
            def matvec(v: Tensor) -> tuple[Tensor, list[Tensor]]:
                jv, pv = jvp(v)
                return v - jv, pv
        else:
            def matvec(v: Tensor) -> Tensor:  # type: ignore[misc]
                return v - jvp(v)
        out = batched_gmres(matvec, first, tol * gnorm, adjoint.iterations,
                            adjoint.restart, payload=payload)
        keep = finite & out.finite
        delta = torch.where(keep[:, None], out.solution, torch.zeros_like(out.solution))
        pays = [torch.where(keep.view(-1, *([1] * (p.ndim - 1))), p, torch.zeros_like(p))
                for p in out.payload]
        stats = AdjointStats("gmres", out.products + 1, out.products_per_system + 1,
                             out.residual / gnorm.clamp(min=1e-300), out.converged)
        return delta, stats, pays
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
    return delta, stats, []
