"""Ready-made games: MaxEnt-MADG's unicycle crossing and the paper's navigation costs.

All builders are batched: pass (B, ...) tensors for per-game private parameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from madg.errors import InvalidValueError
from madg.game.costs import (
    AccelerationNorm,
    Collision,
    ControlEffort,
    Feature,
    FeatureCost,
    GoalDistance,
    InverseDistance,
    ReferenceTracking,
)
from madg.game.dynamics import DYNAMICS, Dynamics, Unicycle
from madg.game.game import Agent, Game

#: MaxEnt-MADG's fixed initial states (x, y, v, theta per agent).
MAXENT_MADG_X0 = {
    2: (-4.0, 0.0, 1.33, 0.0, 0.0, -4.0, 1.33, math.pi / 2),
    3: (
        -4.0,
        0.0,
        1.33,
        0.0,
        2.0,
        3.46,
        1.33,
        -2 * math.pi / 3,
        2.0,
        -3.46,
        1.33,
        2 * math.pi / 3,
    ),
}
#: MaxEnt-MADG's true weights (tracking, control, collision) per agent.
MAXENT_MADG_WEIGHTS = {
    2: ((1.0, 1.0, 8.0), (0.5, 0.5, 10.0)),
    3: ((1.0, 1.0, 8.0), (0.5, 0.5, 10.0), (0.5, 0.5, 8.0)),
}
MAXENT_MADG_FEATURES = ("reference_tracking", "control_effort", "collision")
PAPER_FEATURES = ("goal_distance", "inverse_distance", "acceleration_norm")


def _layout(dynamics: Sequence[Dynamics]) -> tuple[list[slice], list[slice], list[tuple[int, int]]]:
    xs, us, pos = [], [], []
    sx = su = 0
    for d in dynamics:
        xs.append(slice(sx, sx + d.state_dim))
        us.append(slice(su, su + d.control_dim))
        local = getattr(d, "position_indices", (0, 1))
        pos.append((sx + local[0], sx + local[1]))
        sx += d.state_dim
        su += d.control_dim
    return xs, us, pos


def _others(pos: list[tuple[int, int]], i: int) -> tuple[tuple[int, int], ...]:
    return tuple(p for j, p in enumerate(pos) if j != i)


def maxent_madg_game(
    x0: Tensor,
    weights: Tensor | None = None,
    horizon: int = 10,
    dt: float = 0.1,
    radius: float = 0.25,
    reference: Tensor | None = None,
) -> Game:
    """MaxEnt-MADG's game: unicycles with costs
    ``c_i = w1 ||s_i - ref_i||^2 + w2 ||u_i||^2 + w3 (0.2 d + 1)^-10``.

    Args:
        x0: (B, 4N) initial joint states (N = 2 or more).
        weights: (B, N, 3) or (N, 3) weights; default the prior work's (N = 2, 3).
        horizon: game horizon T.
        reference: (B, T_ref + 1, 4N) reference states; default the zero-control rollout
            from x0 (straight lines at constant speed), as in the prior work.
    """
    if x0.ndim == 1:
        x0 = x0.unsqueeze(0)
    N = x0.shape[-1] // 4
    dyn = [Unicycle(dt) for _ in range(N)]
    xs, us, pos = _layout(dyn)
    if weights is None:
        weights = torch.tensor(MAXENT_MADG_WEIGHTS[N], dtype=x0.dtype, device=x0.device)
    if weights.ndim == 2:
        weights = weights.unsqueeze(0)
    if reference is None:
        steps = torch.arange(horizon + 1, dtype=x0.dtype, device=x0.device)
        ref = []
        for i in range(N):
            s = x0[:, xs[i]]
            v, th = s[:, 2:3], s[:, 3:4]
            px = s[:, 0:1] + v * torch.cos(th) * dt * steps
            py = s[:, 1:2] + v * torch.sin(th) * dt * steps
            ref.append(torch.stack([px, py, v.expand_as(px), th.expand_as(px)], dim=-1))
        reference = torch.cat(ref, dim=-1)  # (B, T+1, 4N)
    agents, params = [], []
    for i in range(N):
        feats: tuple[Feature, ...] = (
            ReferenceTracking(state=tuple(range(xs[i].start, xs[i].stop))),
            ControlEffort(control=tuple(range(us[i].start, us[i].stop))),
            Collision(position=pos[i], others=_others(pos, i)),
        )
        agents.append(Agent(dynamics=dyn[i], cost=FeatureCost(feats), name=f"agent{i}"))
        params.append(
            {
                "weights": weights[:, i],
                "radius": torch.full((weights.shape[0],), radius, dtype=x0.dtype, device=x0.device),
                "reference": reference[:, :, xs[i]],
            }
        )
    return Game(
        agents=tuple(agents),
        horizon=horizon,
        dt=dt,
        params=tuple(params),
        time_varying=frozenset({"reference"}),
    )


def navigation_game(
    goals: Tensor,
    weights: Tensor,
    horizon: int = 60,
    dt: float = 0.1,
    dynamics: str = "double_integrator",
    control_effort: float = 0.0,
) -> Game:
    """The paper's navigation game (Sec. IV-B): per agent, goal distance
    ``sqrt(||p - g||^2 + 1e-3)``, inverse distance to every other agent
    ``1 / (||p_i - p_j|| + 1e-6)`` and acceleration norm ``sqrt(||a||^2 + 1e-6)``,
    weighted by private weights; optionally a small quadratic control effort (a 4th
    feature with a fixed weight) that keeps the ECE covariance bounded.

    Args:
        goals: (B, N, 2) private goals.
        weights: (B, N, 3) private weights (goal, inverse distance, acceleration).
        dynamics: "double_integrator" or "unicycle".
    """
    B, N, _ = goals.shape
    if dynamics not in DYNAMICS:
        raise InvalidValueError(f"unknown dynamics {dynamics!r}; choose from {sorted(DYNAMICS)}")
    dyn = [DYNAMICS[dynamics](dt) for _ in range(N)]
    xs, us, pos = _layout(dyn)
    agents, params = [], []
    for i in range(N):
        ctrl = tuple(range(us[i].start, us[i].stop))
        feats: list[Feature] = [
            GoalDistance(position=pos[i]),
            InverseDistance(position=pos[i], others=_others(pos, i)),
            AccelerationNorm(control=ctrl),
        ]
        w = weights[:, i]
        if control_effort > 0:
            feats.append(ControlEffort(control=ctrl))
            w = torch.cat([w, torch.full_like(w[:, :1], control_effort)], dim=-1)
        agents.append(Agent(dynamics=dyn[i], cost=FeatureCost(tuple(feats)), name=f"agent{i}"))
        params.append({"goal": goals[:, i], "weights": w})
    return Game(agents=tuple(agents), horizon=horizon, dt=dt, params=tuple(params))
