"""The learned model: policy, cost and dynamics networks, embeddings and normalisation.

The model works in physical units at its interface (states (..., N, n), controls
(..., N, m), embeddings (..., N, d)) and normalises internally with statistics of the
training data, stored as buffers so a checkpoint carries them. Chained as in the
paper's Fig. 1: PolicyNet gives every agent's control, DynamicsNet (or the known
dynamics) the next state, CostNet each agent's cost.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from madg.errors import DataError
from madg.game.dynamics import DYNAMICS, Dynamics
from madg.learn.config import ModelConfig
from madg.learn.networks import CostNet, DynamicsNet, EgoPolicy, JointPolicy, relative_states


@dataclass(frozen=True)
class ModelSpec:
    """What the model was built for (taken from the training data).

    Attributes:
        num_agents: N of the training data (fixed for the joint policy / joint cost).
        state_dim: n per agent.
        control_dim: m per agent.
        dt: time step of the data.
        dynamics: the data's dynamics name ("double_integrator", "unicycle", "unknown").
        embedding: resolved embedding mode ("episode", "identity", "index").
        num_slots: rows of the embedding table.
        controls: "recorded", "inferred" (from known dynamics) or "none".
        identities: for "identity" embeddings, the agent id of each slot.
    """

    num_agents: int
    state_dim: int
    control_dim: int
    dt: float
    dynamics: str
    embedding: str
    num_slots: int
    controls: str
    identities: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelSpec:
        d = dict(d)
        d["identities"] = tuple(d.get("identities", ()))
        return cls(**d)


STAT_NAMES = (
    "state_mean", "state_std", "control_mean", "control_std",
    "delta_mean", "delta_std", "rel_std", "accel_sq",
)


def known_dynamics(name: str, dt: float) -> Dynamics | None:
    """The madg.game dynamics model called ``name`` (None if unknown)."""
    cls = DYNAMICS.get(name)
    return None if cls is None else cls(dt)


def velocity_of(name: str, dt: float, x: Tensor) -> Tensor | None:
    """Planar velocity (..., 2) of states (..., n) for a known layout, else None."""
    dyn = known_dynamics(name, dt)
    return None if dyn is None else dyn.velocity(x)  # type: ignore[attr-defined]


def compute_stats(states: Tensor, controls: Tensor | None, dynamics: str, dt: float,
                  control_dim: int) -> dict[str, Tensor]:
    """Normalisation statistics of training data states (E, T+1, N, n) and controls
    (E, T, N, m): per-dimension means and standard deviations of states, controls,
    one-step increments and relative states, and the mean squared acceleration."""
    x = states.reshape(-1, states.shape[-1])
    delta = (states[:, 1:] - states[:, :-1]).reshape(-1, states.shape[-1])

    def std(v: Tensor, ref: Tensor | None = None) -> Tensor:
        s = v.std(0, unbiased=False) if v.shape[0] > 1 else torch.ones_like(v[0])
        # Constant dimensions (e.g. a fixed speed) must not divide by ~0.
        if ref is None:
            return torch.clamp(s, min=1e-6)
        return torch.maximum(s, 1e-3 * ref)

    s_std = std(x)
    s_std = torch.maximum(s_std, torch.full_like(s_std, 1e-3) * s_std.max())
    stats = {
        "state_mean": x.mean(0),
        "state_std": s_std,
        "delta_mean": delta.mean(0),
        "delta_std": std(delta, s_std),
    }
    if controls is not None:
        u = controls.reshape(-1, controls.shape[-1])
        c_std = std(u)
        stats["control_mean"] = u.mean(0)
        stats["control_std"] = torch.maximum(c_std, 1e-3 * c_std.max())
    else:
        stats["control_mean"] = x.new_zeros(control_dim)
        stats["control_std"] = x.new_ones(control_dim)
    N = states.shape[2]
    if N > 1:
        rel = relative_states(states).reshape(-1, states.shape[-1])
        stats["rel_std"] = std(rel, s_std)
    else:
        stats["rel_std"] = s_std.clone()
    v = velocity_of(dynamics, dt, states)
    if v is not None:
        acc = (v[:, 1:] - v[:, :-1]) / dt
    else:
        p = states[..., :2]
        acc = (p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2]) / dt**2
    a2 = (acc * acc).sum(-1).mean()
    stats["accel_sq"] = torch.clamp(a2, min=1e-12).reshape(1)
    return {k: stats[k] for k in STAT_NAMES}


class MADGModel(nn.Module):
    """PolicyNet, CostNet, DynamicsNet (or known dynamics) and the embedding table.

    Args:
        config: architecture.
        spec: data-derived sizes (see :class:`ModelSpec`).
        stats: normalisation statistics (see :func:`compute_stats`).
    """

    def __init__(self, config: ModelConfig, spec: ModelSpec, stats: Mapping[str, Tensor]) -> None:
        super().__init__()
        self.config, self.spec = config, spec
        N, n, m, d = spec.num_agents, spec.state_dim, spec.control_dim, config.embedding_dim
        for k in STAT_NAMES:
            if k not in stats:
                raise DataError(f"normalisation statistics lack {k!r}")
            self.register_buffer(k, stats[k].detach().clone().to(torch.get_default_dtype()))
        self.policy: nn.Module
        if config.policy == "joint":
            self.policy = JointPolicy(N, n, m, d, config.policy_hidden, config.policy_layers,
                                      config.activation, config.layer_norm)
        else:
            self.policy = EgoPolicy(n, m, d, config.policy_hidden, config.policy_layers,
                                    config.activation, config.layer_norm, config.pooling)
        self.cost = CostNet(N, n, m, d, config.cost_hidden, config.cost_layers,
                            config.cost_activation, config.cost_context, config.pooling,
                            config.cost_control_prior, config.cost_form, config.cost_residual)
        self.known: Dynamics | None = None
        self.dynamics_net: DynamicsNet | None = None
        if config.dynamics == "known":
            self.known = known_dynamics(spec.dynamics, spec.dt)
            if self.known is None:
                raise DataError(
                    f"model.dynamics='known' needs data with known dynamics "
                    f"({', '.join(DYNAMICS)}), the data has {spec.dynamics!r}"
                )
            if self.known.state_dim != n or self.known.control_dim != m:
                raise DataError(
                    f"{spec.dynamics} has n={self.known.state_dim}, m={self.known.control_dim}; "
                    f"the data has n={n}, m={m}"
                )
        else:
            self.dynamics_net = DynamicsNet(n, m, config.dynamics_hidden, config.dynamics_layers,
                                            config.activation, config.layer_norm,
                                            config.dynamics_residual)
        self.embeddings = nn.Embedding(spec.num_slots, d)
        with torch.no_grad():  # random directions on the unit sphere
            w = torch.randn(spec.num_slots, d)
            self.embeddings.weight.copy_(w / w.norm(dim=-1, keepdim=True).clamp(min=1e-12))

    # ---- layout -------------------------------------------------------------------
    state_mean: Tensor
    state_std: Tensor
    control_mean: Tensor
    control_std: Tensor
    delta_mean: Tensor
    delta_std: Tensor
    rel_std: Tensor
    accel_sq: Tensor

    @property
    def any_agents(self) -> bool:
        """True when every part works for any number of agents."""
        return self.config.policy == "ego" and self.config.cost_context == "pooled"

    def check_agents(self, N: int) -> None:
        if self.spec.num_agents != N and not self.any_agents:
            raise DataError(
                f"the model was trained on {self.spec.num_agents} agents and uses the joint "
                f"{'policy' if self.config.policy == 'joint' else 'cost context'}; "
                f"the data has {N} agents"
            )

    def stats(self) -> dict[str, Tensor]:
        return {k: getattr(self, k) for k in STAT_NAMES}

    # ---- normalisation ------------------------------------------------------------
    def norm_state(self, x: Tensor) -> Tensor:
        return (x - self.state_mean) / self.state_std

    def norm_relative(self, x: Tensor) -> Tensor:
        """Normalised relative states (..., N, N-1, n) of physical states (..., N, n)."""
        return relative_states(x) / self.rel_std

    def norm_control(self, u: Tensor) -> Tensor:
        return (u - self.control_mean) / self.control_std

    def denorm_control(self, u: Tensor) -> Tensor:
        return self.control_mean + self.control_std * u

    # ---- the chain of Fig. 1 ------------------------------------------------------
    def controls(self, x: Tensor, e: Tensor) -> Tensor:
        """PolicyNet: every agent's control (..., N, m) at joint states x (..., N, n)
        with embeddings e (..., N, d)."""
        return self.denorm_control(self.policy(self.norm_state(x), self.norm_relative(x), e))

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """Next states (..., N, n) from states (..., N, n) and controls (..., N, m)."""
        if self.known is not None:
            return self.known(x, u)
        assert self.dynamics_net is not None
        out = self.dynamics_net(self.norm_state(x), self.norm_control(u))
        if self.dynamics_net.residual:
            return x + self.delta_mean + self.delta_std * out
        return self.state_mean + self.state_std * out

    def velocity(self, x: Tensor) -> Tensor | None:
        """Planar velocity (..., 2) if the data's state layout is known, else None."""
        return velocity_of(self.spec.dynamics, self.spec.dt, x)

    def cost_context(self, x: Tensor, e: Tensor) -> Tensor:
        """CostNet's per-agent context (..., N, c) at physical states x (..., N, n)."""
        return self.cost.context(self.norm_state(x), self.norm_relative(x), e)

    def cost_value(self, x: Tensor, u: Tensor, e: Tensor) -> Tensor:
        """Each agent's learned cost (..., N) of its own control u (..., N, m)."""
        return self.cost(self.cost_context(x, e), self.norm_control(u))

    def rollout(self, x0: Tensor, e: Tensor, steps: int) -> tuple[Tensor, Tensor]:
        """Mean rollout of policy and dynamics: states (B, steps+1, N, n) and controls
        (B, steps, N, m) from x0 (B, N, n) with embeddings e (B, N, d)."""
        xs, us = [x0], []
        for _ in range(steps):
            u = self.controls(xs[-1], e)
            us.append(u)
            xs.append(self.step(xs[-1], u))
        if not us:
            return torch.stack(xs, 1), x0.new_zeros(x0.shape[0], 0, x0.shape[1],
                                                    self.spec.control_dim)
        return torch.stack(xs, 1), torch.stack(us, 1)

    def mean_embedding(self) -> Tensor:
        """Mean (d,) of the learned embeddings: the initial guess for a new agent."""
        return self.embeddings.weight.mean(0)

    def forward(self, x: Tensor, e: Tensor) -> Tensor:
        """One step of the chain: next states (..., N, n)."""
        return self.step(x, self.controls(x, e))
