"""Constant-velocity baseline: every agent keeps the velocity of its last observed steps.

The velocity is the finite difference of the last ``history`` observed positions,
v = (p_k - p_{k-h}) / (h dt), and the prediction is p_{k+s} = p_k + s v dt. Exact for
agents moving on straight lines at constant speed (for both built-in dynamics models).
The other state entries are made consistent with that motion where the dynamics are
known (double integrator: velocity v; unicycle: speed |v|, heading of v) and held at
their last observed value otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from madg.errors import InvalidValueError, ShapeError
from madg.evaluate.protocol import PredictionInfo


def constant_velocity(
    observed: Tensor,
    steps: int,
    dt: float,
    dynamics: str = "unknown",
    history: int = 1,
    position: tuple[int, int] = (0, 1),
) -> Tensor:
    """Predict ``steps`` states (E, steps, N, n) after observed states (E, k+1, N, n).

    Args:
        observed: states of steps 0..k (k >= 1).
        steps: number of steps to predict.
        dt: time step (s).
        dynamics: "double_integrator", "unicycle" or anything else (entries other than
            the position held constant).
        history: finite-difference span h (clipped to k); h > 1 averages out noise.
    """
    if observed.ndim != 4 or observed.shape[1] < 2:
        raise ShapeError(
            f"constant velocity needs observed states (E, k+1 >= 2, N, n), got "
            f"{tuple(observed.shape)}"
        )
    if history < 1 or steps < 1:
        raise InvalidValueError(f"history and steps must be >= 1, got {history}, {steps}")
    h = min(history, observed.shape[1] - 1)
    pos = list(position)
    last = observed[:, -1]  # (E, N, n)
    v = (last[..., pos] - observed[:, -1 - h][..., pos]) / (h * dt)  # (E, N, 2)
    s = torch.arange(1, steps + 1, dtype=observed.dtype, device=observed.device)
    out = last.unsqueeze(1).repeat(1, steps, 1, 1)  # (E, steps, N, n)
    out[..., pos] = last[..., pos].unsqueeze(1) + (s * dt)[None, :, None, None] * v.unsqueeze(1)
    if dynamics == "double_integrator":
        out[..., 2:4] = v.unsqueeze(1)
    elif dynamics == "unicycle":
        speed = torch.linalg.vector_norm(v, dim=-1)
        theta = last[..., 3]
        turn = torch.atan2(v[..., 1], v[..., 0]) - theta
        turn = torch.remainder(turn + math.pi, 2 * math.pi) - math.pi  # keep theta continuous
        heading = torch.where(speed > 1e-9, theta + turn, theta)
        out[..., 2] = speed.unsqueeze(1)
        out[..., 3] = heading.unsqueeze(1)
    return out


@dataclass(frozen=True)
class ConstantVelocity:
    """The constant-velocity predictor of the evaluation protocol."""

    history: int = 1
    """Finite-difference span h (steps) of the velocity estimate."""

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        return constant_velocity(observed, info.steps, info.dt, info.dynamics, self.history)
