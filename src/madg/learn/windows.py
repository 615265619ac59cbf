"""Training samples: short windows of all agents drawn from all episodes, batched.

A window (e, t0) of length L holds states x_{t0..t0+L} (L+1, N, n), the controls
u_{t0..t0+L-1} (L, N, m) (recorded, or inferred from known dynamics when the data has
none), the state before it x_{t0-1} (for the finite-difference acceleration of unknown
state layouts) and each agent's embedding slot. Batches are gathered with one indexing
operation; there is no Python loop over samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import DataError
from madg.game.dynamics import DYNAMICS, invert_controls
from madg.learn.config import ModelConfig
from madg.learn.model import ModelSpec


@dataclass(frozen=True)
class Episodes:
    """Episodes prepared for the model (tensors on the training device and dtype).

    Attributes:
        states: (E, T+1, N, n).
        controls: (E, T, N, m) recorded or inferred, or None.
        slots: (E, N) embedding rows, -1 for agents the table has no row for.
        index: (E,) the episodes' positions in the source Dataset.
    """

    states: Tensor
    controls: Tensor | None
    slots: Tensor
    index: Tensor

    @property
    def num_episodes(self) -> int:
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.states.shape[1]) - 1

    def select(self, idx: Tensor) -> Episodes:
        return Episodes(self.states[idx], None if self.controls is None else self.controls[idx],
                        self.slots[idx], self.index[idx])


@dataclass(frozen=True)
class Batch:
    """A batch of B windows of length L (see the module docstring)."""

    states: Tensor  # (B, L+1, N, n)
    controls: Tensor | None  # (B, L, N, m)
    prev: Tensor  # (B, N, n); x_{t0-1}, or x_{t0} where t0 = 0
    slots: Tensor  # (B, N)
    noise: Tensor | None = None  # (B, L, N, K, m) standard normal draws of the ECE sampler

    @property
    def size(self) -> int:
        return int(self.states.shape[0])

    @property
    def length(self) -> int:
        return int(self.states.shape[1]) - 1


#: Latent controls per agent for state-only data under unknown dynamics when
#: ``model.control_dim`` is not given (planar navigation: one per position coordinate).
LATENT_CONTROL_DIM = 2


def resolve_embedding(mode: str, data: Dataset) -> str:
    if mode == "auto":
        return "identity" if data.agent_ids is not None else "episode"
    if mode == "identity" and data.agent_ids is None:
        raise DataError("model.embedding='identity' needs data with agent_ids")
    return mode


def build_spec(train: Dataset, config: ModelConfig) -> ModelSpec:
    """The model spec of training data ``train`` (sizes, embedding slots, controls)."""
    if train.num_episodes == 0:
        raise DataError("the data set has no training episodes (split 0)")
    mode = resolve_embedding(config.embedding, train)
    N = train.num_agents
    identities: tuple[int, ...] = ()
    if mode == "episode":
        slots = train.num_episodes * N
    elif mode == "identity":
        assert train.agent_ids is not None
        identities = tuple(int(i) for i in torch.unique(train.agent_ids).tolist())
        slots = len(identities)
    elif mode == "index":
        slots = N
    else:
        raise DataError(f"unknown embedding mode {mode!r}")
    if train.controls is not None:
        controls, m = "recorded", int(train.controls.shape[-1])
    elif train.dynamics in DYNAMICS:
        inferred = invert_controls(train.states[:1], train.dynamics, train.dt)
        assert inferred is not None
        controls, m = "inferred", int(inferred.shape[-1])
    else:
        # No controls, unknown dynamics: latent controls of the DynamicsNet, by default
        # one per position coordinate (planar agents: 2).
        controls, m = "none", config.control_dim or LATENT_CONTROL_DIM
    return ModelSpec(
        num_agents=N, state_dim=train.state_dim, control_dim=m, dt=float(train.dt),
        dynamics=train.dynamics, embedding=mode, num_slots=slots, controls=controls,
        identities=identities,
    )


def check_compatible(spec: ModelSpec, data: Dataset, any_agents: bool) -> None:
    """Raise DataError if ``data`` does not fit a model built with ``spec``."""
    problems = []
    if data.state_dim != spec.state_dim:
        problems.append(f"state size {data.state_dim} (model: {spec.state_dim})")
    if data.controls is not None and data.control_dim != spec.control_dim:
        problems.append(f"control size {data.control_dim} (model: {spec.control_dim})")
    if data.num_agents != spec.num_agents and not any_agents:
        problems.append(f"{data.num_agents} agents (model: {spec.num_agents}, fixed)")
    if abs(float(data.dt) - spec.dt) > 1e-9:
        problems.append(f"dt {data.dt} (model: {spec.dt})")
    if spec.dynamics != "unknown" and data.dynamics not in (spec.dynamics, "unknown"):
        problems.append(f"dynamics {data.dynamics!r} (model: {spec.dynamics!r})")
    if problems:
        raise DataError("the data does not fit the model: " + "; ".join(problems))


def prepare(data: Dataset, spec: ModelSpec, train_slots: bool, dtype: torch.dtype,
            device: torch.device | str) -> Episodes:
    """Episodes of ``data`` for a model with ``spec``. ``train_slots``: ``data`` is the
    training split the embedding table was built on (episode mode gives its agents rows
    0..E*N-1); otherwise agents get the rows of their identity (identity mode) or index
    (index mode), and -1 where the table has none."""
    E, N = data.num_episodes, data.num_agents
    states = data.states.to(dtype)
    if data.controls is not None:
        controls: Tensor | None = data.controls.to(dtype)
    elif spec.controls in ("recorded", "inferred"):
        controls = invert_controls(states, data.dynamics if data.dynamics != "unknown"
                                  else spec.dynamics, spec.dt)
        if controls is None and spec.controls == "recorded":
            raise DataError("the model was trained with controls; this data has none and "
                            "unknown dynamics, so they cannot be inferred")
    else:
        controls = None
    if spec.embedding == "episode":
        if train_slots:
            slots = torch.arange(E * N, dtype=torch.long).reshape(E, N)
        else:
            slots = torch.full((E, N), -1, dtype=torch.long)
    elif spec.embedding == "identity":
        if data.agent_ids is None:
            slots = torch.full((E, N), -1, dtype=torch.long)
        else:
            lookup = {a: k for k, a in enumerate(spec.identities)}
            slots = torch.tensor([[lookup.get(int(a), -1) for a in row]
                                  for row in data.agent_ids.tolist()], dtype=torch.long)
            slots = slots.reshape(E, N)
    else:
        idx = torch.arange(N, dtype=torch.long)
        slots = torch.where(idx < spec.num_slots, idx, -1).expand(E, N).clone()
    return Episodes(
        states=states.to(device), controls=None if controls is None else controls.to(device),
        slots=slots.to(device), index=torch.arange(E, device=device),
    )


def window_starts(E: int, T: int, L: int, t_min: int = 0, t_max: int | None = None,
                  device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
    """All windows (episode (W,), start (W,)) of length L with t_min <= t0 and
    t0 + L <= t_max (default T), episode-major."""
    t_max = T if t_max is None else t_max
    starts = torch.arange(t_min, t_max - L + 1, device=device)
    if starts.numel() == 0:
        raise DataError(
            f"no window of {L} steps fits steps {t_min}..{t_max} of episodes of {T} steps"
        )
    ep = torch.arange(E, device=device).repeat_interleave(starts.numel())
    return ep, starts.repeat(E)


def gather(data: Episodes, ep: Tensor, t0: Tensor, L: int) -> Batch:
    """The windows (ep, t0) of length L as one :class:`Batch`."""
    steps = t0.unsqueeze(-1) + torch.arange(L + 1, device=t0.device)  # (B, L+1)
    e = ep.unsqueeze(-1)
    states = data.states[e, steps]
    controls = None if data.controls is None else data.controls[e, steps[:, :L]]
    prev = data.states[ep, torch.clamp(t0 - 1, min=0)]
    return Batch(states=states, controls=controls, prev=prev, slots=data.slots[ep])
