"""The game: agents (dynamics, cost), private parameters, horizon and time step.

A :class:`Game` is data. The joint state is the concatenation of the agents' states
and the joint control that of their controls; the index slices of each agent and the
joint dynamics are derived from the agents, never written twice.

Private parameters are per agent, batch-first: ``params[i][name]`` is (B, ...) or
(1, ...) (shared by the batch). Names listed in ``time_varying`` carry a time axis,
(B, T + 1, ...), and the solver hands costs the slice of the current step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import torch
from torch import Tensor

from madg.errors import InvalidTypeError, InvalidValueError, NonFiniteError, ShapeError
from madg.game.costs import Cost
from madg.game.dynamics import Dynamics


@dataclass(frozen=True)
class Agent:
    """One agent: its dynamics, its cost (running and, with ``u=None``, terminal)."""

    dynamics: Dynamics
    cost: Cost
    name: str = ""


@dataclass(frozen=True)
class Game:
    """An N-agent dynamic game over ``horizon`` steps of ``dt`` seconds.

    Attributes:
        agents: the agents, in the order of the joint state and control.
        horizon: number of control steps T (states at t = 0..T).
        dt: time step in seconds (the agents' discrete-time dynamics use it).
        params: per agent, a mapping of private parameter tensors, batch-first.
        time_varying: parameter names that carry a time axis (B, T + 1, ...).
    """

    agents: tuple[Agent, ...]
    horizon: int
    dt: float
    params: tuple[Mapping[str, Tensor], ...] = ()
    time_varying: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if len(self.agents) == 0:
            raise InvalidValueError("a game needs at least one agent")
        if self.horizon < 1:
            raise InvalidValueError(f"horizon must be >= 1, got {self.horizon}")
        if not self.dt > 0:
            raise InvalidValueError(f"dt must be > 0, got {self.dt}")
        if not self.params:
            object.__setattr__(self, "params", tuple({} for _ in self.agents))
        if len(self.params) != len(self.agents):
            raise ShapeError(f"params has {len(self.params)} entries for {len(self.agents)} agents")
        for i, a in enumerate(self.agents):
            dt = getattr(a.dynamics, "dt", None)
            if dt is not None and abs(float(dt) - self.dt) > 1e-12:
                raise InvalidValueError(f"agent {i} dynamics has dt={dt}, the game dt={self.dt}")
        batch = {1}
        for i, p in enumerate(self.params):
            for k, v in p.items():
                if not isinstance(v, Tensor):
                    raise InvalidTypeError(f"params[{i}][{k!r}] must be a torch.Tensor")
                if v.ndim == 0:
                    raise ShapeError(f"params[{i}][{k!r}] must be batch-first (B, ...), got 0-d")
                if not torch.isfinite(v).all():
                    raise NonFiniteError(f"params[{i}][{k!r}] contains NaN or inf")
                if k in self.time_varying and (v.ndim < 2 or v.shape[1] < self.horizon + 1):
                    raise ShapeError(
                        f"time-varying params[{i}][{k!r}] must be (B, T+1={self.horizon + 1}, "
                        f"...), got {tuple(v.shape)}"
                    )
                batch.add(int(v.shape[0]))
        if len(batch - {1}) > 1:
            raise ShapeError(f"params disagree on the batch size: {sorted(batch)}")

    # ---- layout -------------------------------------------------------------------
    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @cached_property
    def state_dims(self) -> tuple[int, ...]:
        return tuple(int(a.dynamics.state_dim) for a in self.agents)

    @cached_property
    def control_dims(self) -> tuple[int, ...]:
        return tuple(int(a.dynamics.control_dim) for a in self.agents)

    @property
    def state_dim(self) -> int:
        return sum(self.state_dims)

    @property
    def control_dim(self) -> int:
        return sum(self.control_dims)

    @cached_property
    def state_slices(self) -> tuple[slice, ...]:
        return _slices(self.state_dims)

    @cached_property
    def control_slices(self) -> tuple[slice, ...]:
        return _slices(self.control_dims)

    @cached_property
    def batch_size(self) -> int:
        """Batch size implied by the parameters (1 if all are shared)."""
        sizes = [int(v.shape[0]) for p in self.params for v in p.values()]
        return max(sizes, default=1)

    def position_indices(self, i: int) -> tuple[int, int]:
        """Joint-state indices of agent i's planar position."""
        local = getattr(self.agents[i].dynamics, "position_indices", (0, 1))
        start = self.state_slices[i].start
        return (start + int(local[0]), start + int(local[1]))

    # ---- dynamics -----------------------------------------------------------------
    @cached_property
    def shared_dynamics(self) -> Dynamics | None:
        """The one dynamics model of all agents, if they share it (then steps batch)."""
        first = self.agents[0].dynamics
        try:
            same = all(a.dynamics == first for a in self.agents[1:])
        except RuntimeError:  # tensors in a dataclass compare elementwise (ambiguous bool)
            same = all(a.dynamics is first for a in self.agents[1:])
        return first if same else None

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """Joint dynamics: x (S, n), u (S, M) -> (S, n)."""
        shared = self.shared_dynamics
        if shared is not None:
            N = self.num_agents
            lead = x.shape[:-1]
            nxt = shared(x.reshape(*lead, N, -1), u.reshape(*lead, N, -1))
            return nxt.reshape(*lead, -1)
        parts = [
            a.dynamics(x[..., xs], u[..., us])
            for a, xs, us in zip(self.agents, self.state_slices, self.control_slices, strict=True)
        ]
        return torch.cat(parts, dim=-1)

    def rollout(self, x0: Tensor, controls: Tensor) -> Tensor:
        """Open-loop states (B, T+1, n) from x0 (B, n) and controls (B, T, M)."""
        xs = [x0]
        for t in range(controls.shape[1]):
            xs.append(self.step(xs[-1], controls[:, t]))
        return torch.stack(xs, dim=1)

    # ---- parameters ---------------------------------------------------------------
    def with_params(self, params: Sequence[Mapping[str, Tensor]]) -> Game:
        """The same game with other private parameters."""
        return replace(self, params=tuple(params))

    def select(self, index: Tensor) -> Game:
        """The sub-batch of games ``index`` (1-D long tensor); shared params stay shared."""
        params = tuple(
            {
                k: (v if v.shape[0] == 1 else v.index_select(0, index.to(v.device)))
                for k, v in p.items()
            }
            for p in self.params
        )
        return replace(self, params=params)

    def check_state(self, x0: Tensor) -> Tensor:
        """Validate an initial joint state (B, n) or (n,); returns (B, n)."""
        if not isinstance(x0, Tensor):
            raise InvalidTypeError(f"x0 must be a torch.Tensor, got {type(x0).__name__}")
        if not x0.is_floating_point():
            raise InvalidTypeError(f"x0 must be a floating-point tensor (float64 or float32), "
                                   f"got {x0.dtype}")
        if x0.ndim == 1:
            x0 = x0.unsqueeze(0)
        if x0.ndim != 2 or x0.shape[-1] != self.state_dim:
            raise ShapeError(
                f"x0 must be (B, n={self.state_dim}) for agents with state sizes "
                f"{list(self.state_dims)}, got {tuple(x0.shape)}"
            )
        if not torch.isfinite(x0).all():
            raise NonFiniteError("x0 contains NaN or inf")
        b = self.batch_size
        if b != 1 and x0.shape[0] not in (1, b):
            raise ShapeError(f"x0 has batch {x0.shape[0]} but the game's params have batch {b}")
        if x0.shape[0] == 1 and b > 1:
            x0 = x0.expand(b, -1)
        return x0


def _slices(dims: Sequence[int]) -> tuple[slice, ...]:
    out, start = [], 0
    for d in dims:
        out.append(slice(start, start + d))
        start += d
    return tuple(out)
