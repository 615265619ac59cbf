"""Agent dynamics: discrete-time, batch-first torch callables.

A dynamics model maps an agent's state ``x`` (S, n_i) and control ``u`` (S, m_i) to the
next state (S, n_i). Any object with ``state_dim``, ``control_dim`` and such a
``__call__`` satisfies :class:`Dynamics`, so a learned ``nn.Module`` drops into the
solver unchanged. The solver differentiates it with ``torch.func``; it must therefore be
a pure function of its inputs (no in-place writes to them, no data-dependent Python
control flow on tensor values).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor


@runtime_checkable
class Dynamics(Protocol):
    """Discrete-time dynamics of one agent: ``x_next = f(x, u)``."""

    @property
    def state_dim(self) -> int: ...

    @property
    def control_dim(self) -> int: ...

    def __call__(self, x: Tensor, u: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class DoubleIntegrator:
    """Planar double integrator, forward Euler.

    State (x, y, vx, vy), control (ax, ay):
    p+ = p + v dt,  v+ = v + a dt.
    """

    dt: float = 0.1
    state_dim: int = 4
    control_dim: int = 2
    position_indices: tuple[int, int] = (0, 1)
    velocity_indices: tuple[int, int] = (2, 3)

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        p, v = x[..., 0:2], x[..., 2:4]
        return torch.cat([p + v * self.dt, v + u * self.dt], dim=-1)

    def velocity(self, x: Tensor) -> Tensor:
        """Planar velocity (..., 2) of states (..., 4)."""
        return x[..., 2:4]


@dataclass(frozen=True)
class Unicycle:
    """Unicycle, forward Euler (the MaxEnt-MADG model).

    State (x, y, v, theta), control (a, omega):
    x+ = x + v cos(theta) dt, y+ = y + v sin(theta) dt, v+ = v + a dt,
    theta+ = theta + omega dt.
    """

    dt: float = 0.1
    state_dim: int = 4
    control_dim: int = 2
    position_indices: tuple[int, int] = (0, 1)

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        px, py, v, th = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        a, w = u[..., 0], u[..., 1]
        dt = self.dt
        return torch.stack(
            [px + v * torch.cos(th) * dt, py + v * torch.sin(th) * dt, v + a * dt, th + w * dt],
            dim=-1,
        )

    def velocity(self, x: Tensor) -> Tensor:
        """Planar velocity (..., 2) of states (..., 4)."""
        v, th = x[..., 2], x[..., 3]
        return torch.stack([v * torch.cos(th), v * torch.sin(th)], dim=-1)


@dataclass(frozen=True)
class LinearDynamics:
    """Time-invariant linear dynamics ``x+ = A x + B u`` (for LQ games and tests)."""

    A: Tensor
    B: Tensor

    @property
    def state_dim(self) -> int:
        return int(self.A.shape[-1])

    @property
    def control_dim(self) -> int:
        return int(self.B.shape[-1])

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        A = self.A.to(x)
        B = self.B.to(x)
        return x @ A.transpose(-1, -2) + u @ B.transpose(-1, -2)
