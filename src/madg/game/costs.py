"""Agent costs: batch-first torch callables of (joint state, joint control, time, params).

A cost maps the joint state ``x`` (S, n), the joint control ``u`` (S, M) or ``None`` at
the terminal step, the step index ``t`` (S,) and the agent's private parameters (each
(S, ...)) to one cost per sample (S,). Any callable of that form satisfies :class:`Cost`,
so a learned cost network drops into the solver unchanged.

Built-in costs are weighted sums of feature functions, ``c_i = sum_k w_k phi_k`` with the
weights ``params["weights"]`` (S, K) private to the agent:

* the paper's features (Sec. IV-B): goal distance ``sqrt(||p - g||^2 + 1e-3)``, inverse
  distance ``1 / (||p_i - p_j|| + 1e-6)`` and acceleration norm ``sqrt(sum a^2 + 1e-6)``
  (zero without a control);
* MaxEnt-MADG's: reference tracking ``||s_i - ref_i(t)||^2``, control effort ``||u_i||^2``
  and collision ``(0.2 d + 1)^-10`` with ``d = ||p_i - p_j|| - 2r``;
* a goal-quadratic ``||p - g||^2`` and velocity ``||v||^2`` for convenience, and the
  general :class:`QuadraticCost`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Protocol, runtime_checkable

import torch
from torch import Tensor

Params = Mapping[str, Tensor]


class FeatureForm(IntEnum):
    """The closed forms the compiled expansion knows (:mod:`madg.solve.kernels.features`):
    a built-in feature class declares its own as ``kernel_code``."""

    SQUARED = 0
    """||z_in - offset||^2 over the feature's inputs."""
    SMOOTH_NORM = 1
    """sqrt(||z_in - offset||^2 + eps) over the feature's inputs."""
    INVERSE_DISTANCE = 2
    """sum_j 1 / (||p_i - p_j|| + eps)."""
    COLLISION = 3
    """sum_j (scale (||p_i - p_j|| - 2 radius) + 1)^-power."""


@runtime_checkable
class Cost(Protocol):
    """Cost of one agent: (x (S, n), u (S, M) | None, t (S,), params) -> (S,)."""

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor: ...


@runtime_checkable
class Feature(Protocol):
    """One cost feature phi(x, u, t, params) -> (S,). ``name`` labels its weight."""

    @property
    def name(self) -> str: ...

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor: ...


def _idx(indices: Sequence[int]) -> list[int]:
    return list(indices)


def _zeros(x: Tensor) -> Tensor:
    return x.new_zeros(x.shape[:-1])


def _square_derivatives(d: Tensor) -> tuple[Tensor, Tensor]:
    """Gradient 2d (S, k) and Hessian 2I (S, k, k) of ||d||^2 in d."""
    k = d.shape[-1]
    eye = torch.eye(k, dtype=d.dtype, device=d.device)
    return 2.0 * d, (2.0 * eye).expand(*d.shape[:-1], k, k)


def _smooth_norm_derivatives(d: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """Gradient d/s and Hessian I/s - dd'/s^3 of s = sqrt(||d||^2 + eps) in d."""
    k = d.shape[-1]
    inv = torch.rsqrt((d * d).sum(-1) + eps)  # 1/s
    g = d * inv.unsqueeze(-1)
    eye = torch.eye(k, dtype=d.dtype, device=d.device)
    h = inv[..., None, None] * (eye - g.unsqueeze(-1) * g.unsqueeze(-2))
    return g, h


def radial_pair_derivatives(
    delta: Tensor, r: Tensor, f1: Tensor, f2: Tensor
) -> tuple[Tensor, Tensor]:
    """Gradient (S, J, 2) and Hessian (S, J, 2, 2) in delta of f(r), r = sqrt(|delta|^2 + e),
    from the radial derivatives f1 = f'(r), f2 = f''(r) (each (S, J)):
    grad = f1 delta / r, hess = (f2 / r^2 - f1 / r^3) delta delta' + (f1 / r) I."""
    inv = 1.0 / r
    g = (f1 * inv).unsqueeze(-1) * delta
    alpha = (f2 - f1 * inv) * inv * inv
    eye = torch.eye(2, dtype=delta.dtype, device=delta.device)
    h = alpha[..., None, None] * (delta.unsqueeze(-1) * delta.unsqueeze(-2))
    h = h + (f1 * inv)[..., None, None] * eye
    return g, h


class _SquaredResidual:
    """A local feature ``||r||^2`` of a residual r(x, u, params) over its inputs (zero
    when r needs the control and there is none), with closed-form derivatives."""

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor | None:
        raise NotImplementedError

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        r = self.residual(x, u, params)
        return _zeros(x) if r is None else (r * r).sum(-1)

    def derivatives(
        self, x: Tensor, u: Tensor | None, t: Tensor, params: Params
    ) -> tuple[Tensor, Tensor]:
        """Closed-form gradient (S, k) and Hessian (S, k, k) over the feature's inputs."""
        r = self.residual(x, u, params)
        assert r is not None, "control features have no derivatives at the terminal step"
        return _square_derivatives(r)


class _SmoothNormResidual(_SquaredResidual):
    """A local feature ``sqrt(||r||^2 + eps)`` (zero without its control)."""

    eps: float

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        r = self.residual(x, u, params)
        return _zeros(x) if r is None else torch.sqrt((r * r).sum(-1) + self.eps)

    def derivatives(
        self, x: Tensor, u: Tensor | None, t: Tensor, params: Params
    ) -> tuple[Tensor, Tensor]:
        r = self.residual(x, u, params)
        assert r is not None, "control features have no derivatives at the terminal step"
        return _smooth_norm_derivatives(r, self.eps)


@dataclass(frozen=True)
class GoalDistance(_SmoothNormResidual):
    """Smoothed distance to the goal, ``sqrt(||p - g||^2 + eps)``; param ``goal`` (S, 2)."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SMOOTH_NORM
    kernel_offset: ClassVar[str | None] = "goal"

    position: tuple[int, int]
    eps: float = 1e-3
    name: str = "goal_distance"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        """Indices into z = (x, u) (u offset by n) the feature depends on."""
        return self.position

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor:
        return x[..., _idx(self.position)] - params["goal"]


@dataclass(frozen=True)
class GoalQuadratic(_SquaredResidual):
    """Squared distance to the goal, ``||p - g||^2``; param ``goal`` (S, 2)."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SQUARED
    kernel_offset: ClassVar[str | None] = "goal"

    position: tuple[int, int]
    name: str = "goal_quadratic"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return self.position

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor:
        return x[..., _idx(self.position)] - params["goal"]


def _relative(x: Tensor, position: tuple[int, int], others: tuple[tuple[int, int], ...]) -> Tensor:
    """Relative positions p_i - p_j (S, J, 2) to each other agent j."""
    p = x[..., _idx(position)]
    q = torch.stack([x[..., _idx(o)] for o in others], dim=-2)  # (S, J, 2)
    return p.unsqueeze(-2) - q


def _norm(delta: Tensor) -> Tensor:
    # sqrt with a tiny floor keeps the derivative finite at exact coincidence.
    return torch.sqrt((delta * delta).sum(-1) + 1e-12)


@dataclass(frozen=True)
class InverseDistance:
    """Sum over the other agents of ``1 / (||p_i - p_j|| + eps)``."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.INVERSE_DISTANCE
    kernel_radius: ClassVar[str | None] = None

    position: tuple[int, int]
    others: tuple[tuple[int, int], ...]
    eps: float = 1e-6
    name: str = "inverse_distance"

    def kernel_constants(self) -> tuple[float, float, float]:
        """(eps, scale, power) of the compiled expansion's pairwise form."""
        return (self.eps, 0.0, 0.0)

    def pair(self, delta: Tensor, params: Params) -> Tensor:
        """Per-pair values (S, J) from relative positions delta (S, J, 2)."""
        return 1.0 / (_norm(delta) + self.eps)

    def pair_derivatives(self, delta: Tensor, params: Params) -> tuple[Tensor, Tensor]:
        """Closed-form gradient (S, J, 2) and Hessian (S, J, 2, 2) of :meth:`pair` in delta."""
        r = _norm(delta)
        inv = 1.0 / (r + self.eps)
        return radial_pair_derivatives(delta, r, -inv * inv, 2.0 * inv * inv * inv)

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        return self.pair(_relative(x, self.position, self.others), params).sum(-1)


@dataclass(frozen=True)
class Collision:
    """MaxEnt-MADG's collision cost, sum over others of ``(scale d + 1)^-power``,
    ``d = ||p_i - p_j|| - 2 r``; param ``radius`` (S,)."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.COLLISION
    kernel_radius: ClassVar[str | None] = "radius"
    """The parameter holding the radius r (S,)."""

    position: tuple[int, int]
    others: tuple[tuple[int, int], ...]
    scale: float = 0.2
    power: float = 10.0
    name: str = "collision"

    def kernel_constants(self) -> tuple[float, float, float]:
        """(eps, scale, power) of the compiled expansion's pairwise form."""
        return (0.0, self.scale, self.power)

    def pair(self, delta: Tensor, params: Params) -> Tensor:
        """Per-pair values (S, J) from relative positions delta (S, J, 2)."""
        d = _norm(delta) - 2.0 * params["radius"].unsqueeze(-1)
        # The base stays positive for d > -1/scale; clamp so a deep overlap cannot flip it.
        base = torch.clamp(self.scale * d + 1.0, min=1e-3)
        return base.pow(-self.power)

    def pair_derivatives(self, delta: Tensor, params: Params) -> tuple[Tensor, Tensor]:
        """Closed-form gradient (S, J, 2) and Hessian (S, J, 2, 2) of :meth:`pair` in delta
        (zero where the base is clamped, as autodiff gives)."""
        r = _norm(delta)
        raw = self.scale * (r - 2.0 * params["radius"].unsqueeze(-1)) + 1.0
        live = raw > 1e-3
        base = torch.clamp(raw, min=1e-3)
        p, sc = self.power, self.scale
        f1 = torch.where(live, -p * sc * base.pow(-p - 1.0), torch.zeros_like(base))
        f2 = torch.where(live, p * (p + 1.0) * sc * sc * base.pow(-p - 2.0), torch.zeros_like(base))
        return radial_pair_derivatives(delta, r, f1, f2)

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        return self.pair(_relative(x, self.position, self.others), params).sum(-1)


@dataclass(frozen=True)
class AccelerationNorm(_SmoothNormResidual):
    """Smoothed norm of the agent's control, ``sqrt(||u_i||^2 + eps)``; 0 without control."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SMOOTH_NORM
    kernel_offset: ClassVar[str | None] = None

    control: tuple[int, ...]
    eps: float = 1e-6
    name: str = "acceleration_norm"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return tuple(n + c for c in self.control)

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor | None:
        return None if u is None else u[..., _idx(self.control)]


@dataclass(frozen=True)
class ControlEffort(_SquaredResidual):
    """Squared norm of the agent's control, ``||u_i||^2``; 0 without control."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SQUARED
    kernel_offset: ClassVar[str | None] = None

    control: tuple[int, ...]
    name: str = "control_effort"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return tuple(n + c for c in self.control)

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor | None:
        return None if u is None else u[..., _idx(self.control)]


@dataclass(frozen=True)
class ReferenceTracking(_SquaredResidual):
    """Squared distance of the agent's state to its reference, ``||s_i - ref_i(t)||^2``;
    param ``reference`` (S, n_i), time-varying (the solver slices it at step t)."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SQUARED
    kernel_offset: ClassVar[str | None] = "reference"

    state: tuple[int, ...]
    name: str = "reference_tracking"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return self.state

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor:
        return x[..., _idx(self.state)] - params["reference"]


@dataclass(frozen=True)
class Speed(_SquaredResidual):
    """Squared planar speed ``||v||^2`` from explicit velocity indices."""

    kernel_code: ClassVar[FeatureForm] = FeatureForm.SQUARED
    kernel_offset: ClassVar[str | None] = None

    velocity: tuple[int, int]
    name: str = "speed"
    convex: bool = True

    def inputs(self, n: int) -> tuple[int, ...]:
        return self.velocity

    def residual(self, x: Tensor, u: Tensor | None, params: Params) -> Tensor:
        return x[..., _idx(self.velocity)]


@dataclass(frozen=True)
class FeatureCost:
    """``c_i(x, u, t) = sum_k w_k phi_k(x, u, t)`` with ``w = params["weights"]`` (S, K).

    ``terminal`` says whether the state features also count at the final step (control
    features are zero there, as the paper's acceleration cost "returns 0 if no action is
    provided").
    """

    features: tuple[Feature, ...]
    terminal: bool = True

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def feature_values(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        """Feature values (S, K)."""
        return torch.stack([f(x, u, t, params) for f in self.features], dim=-1)

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        phi = self.feature_values(x, u, t, params)
        c = (params["weights"] * phi).sum(-1)
        if u is None and not self.terminal:
            return c * 0.0
        return c


@dataclass(frozen=True)
class QuadraticCost:
    """General quadratic cost (1/2 convention), time-invariant:

    running  ``1/2 x'Qx + q'x + 1/2 u'Ru + u'Hx + r'u``,
    terminal ``1/2 x'Q_T x + q_T'x``.

    Shapes: Q (n, n), q (n,), R (M, M), H (M, n), r (M,); unset terms are zero and
    Q_T, q_T default to Q, q.
    """

    Q: Tensor
    R: Tensor
    q: Tensor | None = None
    H: Tensor | None = None
    r: Tensor | None = None
    Q_T: Tensor | None = None
    q_T: Tensor | None = None

    def __call__(self, x: Tensor, u: Tensor | None, t: Tensor, params: Params) -> Tensor:
        terminal = u is None
        Q = self.Q_T if terminal and self.Q_T is not None else self.Q
        q = self.q_T if terminal and self.q_T is not None else self.q
        c = 0.5 * torch.einsum("...i,ij,...j->...", x, Q.to(x), x)
        if q is not None:
            c = c + x @ q.to(x)
        if u is not None:
            c = c + 0.5 * torch.einsum("...i,ij,...j->...", u, self.R.to(x), u)
            if self.H is not None:
                c = c + torch.einsum("...i,ij,...j->...", u, self.H.to(x), x)
            if self.r is not None:
                c = c + u @ self.r.to(x)
        return c
