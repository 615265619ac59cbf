"""The forward solver's Levenberg-Marquardt shift rule, in one place for every caller
(the fused candidate evaluation, the torch solver's LQ solve, the differentiable solve
and the implicit gradient's recorded LQ pass).

A game whose LQ problem is ill-posed at its shift mu (an agent's own-control block not
positive definite, a coupled system singular) is solved again at mu * 10, from 1e-3
where mu is 0, up to ``max_regularization_increases`` times; the next iteration of a
game tries mu / 10 first (back to the settings' base below 1e-3). The shift itself (each
agent's state Hessians + mu I) is :func:`madg.solve.regularize.shift_regularize` on the
stage form and :func:`madg.solve.differentiable.shift_states` on the fields."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

SHIFT_FLOOR = 1e-3
"""The first shift of a game ill-posed at mu = 0."""
SHIFT_GROWTH = 10.0
"""The factor of each increase."""


def raised_shift(mu: Tensor) -> Tensor:
    """The next shift of games ill-posed at ``mu``: mu * 10, at least 1e-3."""
    return torch.clamp(mu * SHIFT_GROWTH, min=SHIFT_FLOOR)


def lowered_shift(mu: Tensor, base: float) -> Tensor:
    """The shift an iteration tries first after one at ``mu``: mu / 10, back to
    ``base`` (the settings' ``state_regularization``) below 1e-3."""
    low = mu * (1.0 / SHIFT_GROWTH)  # (as mu * 0.1, bit for bit)
    return torch.where(low < SHIFT_FLOOR, torch.full_like(low, base), low)


def grow_shift(mu: Tensor, ok: Tensor, probe: Callable[[Tensor], Tensor],
               increases: int) -> tuple[Tensor, Tensor]:
    """The rule over a batch: while some game is not ``ok`` (B,) and fewer than
    ``increases`` raises were made, raise those games' shifts and ``probe`` the new
    shifts (B,) (it returns ok per game). Returns the shifts and the last ok."""
    for _ in range(increases):
        if bool(ok.all()):
            break
        mu = torch.where(ok, mu, raised_shift(mu))
        ok = probe(mu)
    return mu, ok
