"""Agent dynamics: discrete-time, batch-first torch callables.

A dynamics model maps an agent's state ``x`` (S, n_i) and control ``u`` (S, m_i) to the
next state (S, n_i). Any object with ``state_dim``, ``control_dim`` and such a
``__call__`` satisfies :class:`Dynamics`, so a learned ``nn.Module`` drops into the
solver unchanged. The solver differentiates it with autograd; it must therefore be
a pure function of its inputs (no in-place writes to them, no data-dependent Python
control flow on tensor values). A model may also provide ``jacobians(x, u)`` returning
its Jacobians (S, n_i, n_i) and (S, n_i, m_i) in closed form, which the solver then
uses instead of autograd (the built-in models do).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from madg.errors import DataError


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

    name: ClassVar[str] = "double_integrator"
    kernel_code: ClassVar[int] = 0
    """The compiled kernels' code of this model (:mod:`madg.solve.kernels.dynamics`)."""
    dt: float = 0.1
    state_dim: int = 4
    control_dim: int = 2
    position_indices: tuple[int, int] = (0, 1)
    velocity_indices: tuple[int, int] = (2, 3)

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        # x + dt (v, a): one fused update (few torch calls matter in the solver's loops).
        return x + torch.cat([x[..., 2:4], u], dim=-1) * self.dt

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Closed-form df/dx (S, 4, 4) and df/du (S, 4, 2) (constant)."""
        A = torch.eye(4, dtype=x.dtype, device=x.device)
        A[0, 2] = A[1, 3] = self.dt
        B = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        B[2, 0] = B[3, 1] = self.dt
        lead = x.shape[:-1]
        return A.expand(*lead, 4, 4), B.expand(*lead, 4, 2)

    def velocity(self, x: Tensor) -> Tensor:
        """Planar velocity (..., 2) of states (..., 4)."""
        return x[..., 2:4]

    def invert(self, x: Tensor, x_next: Tensor) -> Tensor:
        """The control (..., 2) taking x to x_next (exact for this forward Euler model)."""
        return (x_next[..., 2:4] - x[..., 2:4]) / self.dt

    @staticmethod
    def jacobian_pattern() -> tuple[np.ndarray, np.ndarray]:
        """The entries of df/dx (4, 4) and df/du (4, 2) that can be nonzero."""
        A = np.eye(4, dtype=bool)
        A[0, 2] = A[1, 3] = True
        B = np.zeros((4, 2), dtype=bool)
        B[2, 0] = B[3, 1] = True
        return A, B


@dataclass(frozen=True)
class Unicycle:
    """Unicycle, forward Euler (the MaxEnt-MADG model).

    State (x, y, v, theta), control (a, omega):
    x+ = x + v cos(theta) dt, y+ = y + v sin(theta) dt, v+ = v + a dt,
    theta+ = theta + omega dt.
    """

    name: ClassVar[str] = "unicycle"
    kernel_code: ClassVar[int] = 1
    """The compiled kernels' code of this model (:mod:`madg.solve.kernels.dynamics`)."""
    dt: float = 0.1
    state_dim: int = 4
    control_dim: int = 2
    position_indices: tuple[int, int] = (0, 1)

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        v, th = x[..., 2:3], x[..., 3:4]
        # x + dt (v cos(theta), v sin(theta), a, omega) in one fused update.
        rate = torch.cat([v * torch.cos(th), v * torch.sin(th), u], dim=-1)
        return x + rate * self.dt

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Closed-form df/dx (S, 4, 4) and df/du (S, 4, 2)."""
        v, th = x[..., 2], x[..., 3]
        dt = self.dt
        c, s = torch.cos(th) * dt, torch.sin(th) * dt
        lead = x.shape[:-1]
        A = torch.eye(4, dtype=x.dtype, device=x.device).repeat(*lead, 1, 1)
        A[..., 0, 2], A[..., 0, 3] = c, -v * s
        A[..., 1, 2], A[..., 1, 3] = s, v * c
        B = torch.zeros(4, 2, dtype=x.dtype, device=x.device)
        B[2, 0] = B[3, 1] = dt
        return A, B.expand(*lead, 4, 2)

    def velocity(self, x: Tensor) -> Tensor:
        """Planar velocity (..., 2) of states (..., 4)."""
        v, th = x[..., 2], x[..., 3]
        return torch.stack([v * torch.cos(th), v * torch.sin(th)], dim=-1)

    def invert(self, x: Tensor, x_next: Tensor) -> Tensor:
        """The control (a, omega) (..., 2) taking x to x_next (exact for this forward
        Euler model); the heading change is unwrapped to (-pi, pi], so data that stores
        headings wrapped inverts to the same controls."""
        dv = x_next[..., 2] - x[..., 2]
        dth = x_next[..., 3] - x[..., 3]
        dth = torch.atan2(torch.sin(dth), torch.cos(dth))
        return torch.stack([dv, dth], dim=-1) / self.dt

    @staticmethod
    def jacobian_pattern() -> tuple[np.ndarray, np.ndarray]:
        """The entries of df/dx (4, 4) and df/du (4, 2) that can be nonzero."""
        A = np.eye(4, dtype=bool)
        A[0:2, 2:4] = True
        B = np.zeros((4, 2), dtype=bool)
        B[2, 0] = B[3, 1] = True
        return A, B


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

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """df/dx = A (S, n, n) and df/du = B (S, n, m)."""
        lead = x.shape[:-1]
        A, B = self.A.to(x), self.B.to(x)
        return A.expand(*lead, *A.shape[-2:]), B.expand(*lead, *B.shape[-2:])


#: The built-in models by the names data sets record (the one registry of madg).
DYNAMICS: dict[str, type[DoubleIntegrator] | type[Unicycle]] = {
    DoubleIntegrator.name: DoubleIntegrator,
    Unicycle.name: Unicycle,
}


def dynamics_by_name(name: str, dt: float) -> DoubleIntegrator | Unicycle:
    """The built-in model called ``name`` with time step dt (DataError if unknown)."""
    cls = DYNAMICS.get(name)
    if cls is None:
        raise DataError(f"dynamics {name!r} are not known (known: {', '.join(sorted(DYNAMICS))})")
    return cls(dt)


def invert_controls(states: Tensor, name: str, dt: float) -> Tensor | None:
    """Controls (..., T, N, m) that reproduce states (..., T+1, N, n) under the built-in
    model called ``name`` (exact inversion), or None when ``name`` is not built in.
    Every caller that needs controls of state-only data goes through this function."""
    cls = DYNAMICS.get(name)
    if cls is None:
        return None
    return cls(dt).invert(states[..., :-1, :, :], states[..., 1:, :, :])
