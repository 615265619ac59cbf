"""The crossing scenario with N >= 3 agents (``madg generate --scenario crossing
--agents 3``): every agent's straight start-goal path runs through a common crossing
point at about the same time, so each must avoid all the others.

Geometry (a generalisation of the two-agent crossing, :class:`CrossingConfig`'s
ranges): a crossing point c uniform in [-crossing_region, crossing_region]^2; agent k
heads along the line at angle theta_0 + k pi / N (+- 0.15 rad jitter), in either
direction, so neighbouring lines cross at about 180/N degrees (60 and 120 for three
agents, 45, 90 and 135 for four); its path length L_k is in ``path_length``, it reaches c
at the fraction f_k = 1/2 +- ``timing_jitter`` of it, from rest or ``initial_speed``.
Costs as in the two-agent crossing (the paper's features, inverse distance summed over
the others). Warm starts: every agent swerves to its right (a roundabout), the retry
candidate to its left.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from madg.data.scenarios import CrossingConfig, Episodes

HEADING_JITTER = 0.15
"""Half-width (rad) of the jitter of each agent's line around theta_0 + k pi / N."""


def crossing_draws(num_agents: int) -> int:
    """Uniforms per episode of the N-agent crossing."""
    return 3 + 8 * num_agents


def crossing_many(cfg: CrossingConfig, u: Tensor, weights: Tensor | None = None) -> Episodes:
    """B episodes of the N-agent crossing from uniforms u (B, 3 + 8N); ``weights``
    (B, N, 3) replaces the drawn weights."""
    from madg.data.scenarios import _navigation, _paper_weights, _rot, _span, _unit

    B, N = u.shape[0], cfg.num_agents
    c = _span(u[:, 0:2], (-cfg.crossing_region, cfg.crossing_region))
    k = torch.arange(N, dtype=u.dtype, device=u.device)
    th = 2 * math.pi * u[:, 2:3] + math.pi * k / N
    th = th + _span(u[:, 3 : 3 + N], (-HEADING_JITTER, HEADING_JITTER))
    th = th + math.pi * (u[:, 3 + N : 3 + 2 * N] < 0.5).to(u.dtype)
    e = torch.stack([torch.cos(th), torch.sin(th)], -1)  # (B, N, 2)
    length = _span(u[:, 3 + 2 * N : 3 + 3 * N], cfg.path_length).unsqueeze(-1)
    frac = _span(u[:, 3 + 3 * N : 3 + 4 * N],
                 (0.5 - cfg.timing_jitter, 0.5 + cfg.timing_jitter)).unsqueeze(-1)
    start = c[:, None] - frac * length * e
    goal = c[:, None] + (1 - frac) * length * e
    v0 = _span(u[:, 3 + 4 * N : 3 + 5 * N], cfg.initial_speed).unsqueeze(-1) * e
    w = weights
    if w is None:
        w = _paper_weights(u[:, 3 + 5 * N : 3 + 8 * N].reshape(B, N, 3), cfg)
    heading = _unit(goal - start)
    right = _rot(heading, torch.full_like(heading[..., 0], -math.pi / 2))
    return _navigation(cfg, start, goal, v0, w, [right, -right])
