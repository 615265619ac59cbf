"""The in-memory data set of multi-agent trajectories.

Shapes (E episodes, T steps, N agents, n state and m control size per agent):
states (E, T+1, N, n), controls (E, T, N, m) or None (state-only demonstrations),
private parameters ``params[name]`` (E, N, k), agent identities (E, N) or None,
and the split of each episode (E,) with values :data:`TRAIN`, :data:`VAL`, :data:`TEST`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from madg.errors import DataError

MAX_MAGNITUDE = 1e15
"""The largest magnitude a state, control or parameter entry may have. Far beyond any
trajectory in metres or seconds, it keeps derived quantities finite: squared distances
overflow float32 (the training precision) near 1e19 and float64 (the statistics) near
1e154, which turned the minimum-distance quantiles of an import into inf and NaN."""

if TYPE_CHECKING:
    from madg.data.spec import GenerationSpec

TRAIN, VAL, TEST = 0, 1, 2
SPLIT_NAMES = {"train": TRAIN, "val": VAL, "test": TEST}


@dataclass(frozen=True)
class Dataset:
    """Trajectories of N agents, validated on construction.

    Attributes:
        states: (E, T+1, N, n) float64 agent states.
        controls: (E, T, N, m) float64 controls, or None when not recorded.
        params: private parameters per agent, name -> (E, N, k) float64 (the ground
            truth the learned embeddings are probed against), e.g. ``goal`` (k=2) and
            ``weights`` (k=K, named by ``weight_names``).
        split: (E,) int64 episode split: 0 train, 1 val, 2 test.
        dt: time step in seconds.
        dynamics: name of the agents' dynamics ("double_integrator", "unicycle", or
            "unknown" for imported data).
        scenario: scenario name ("crossing", "maxent-madg", "circle", "imported", ...).
        settings: the generating settings (JSON-serialisable).
        agent_ids: (E, N) int64 identities from a finite population, or None.
        weight_names: the names of the entries of ``params["weights"]``.
        seed: the seed the data was generated with (or None).
        stats: quality statistics (JSON-serialisable), see :mod:`madg.data.stats`.
        episode_index: (E,) int64 index of each episode in the run that generated it
            (shards and merges keep it), or None.
    """

    states: Tensor
    controls: Tensor | None
    params: Mapping[str, Tensor]
    split: Tensor
    dt: float
    dynamics: str = "unknown"
    scenario: str = "unknown"
    settings: Mapping[str, Any] = field(default_factory=dict)
    agent_ids: Tensor | None = None
    weight_names: tuple[str, ...] = ()
    seed: int | None = None
    stats: Mapping[str, Any] = field(default_factory=dict)
    episode_index: Tensor | None = None

    def __post_init__(self) -> None:
        s = self.states
        if not isinstance(s, Tensor) or s.ndim != 4:
            raise DataError(f"states must be a (E, T+1, N, n) tensor, got {_shape(s)}")
        E, T1, N, _ = s.shape
        if T1 < 2:
            raise DataError(f"states need at least 2 time steps, got T+1={T1}")
        if not torch.isfinite(s).all():
            raise DataError("states contain NaN or inf")
        check_magnitude(s, "states")
        if self.controls is not None:
            c = self.controls
            if c.ndim != 4 or tuple(c.shape[:3]) != (E, T1 - 1, N):
                raise DataError(
                    f"controls must be (E={E}, T={T1 - 1}, N={N}, m), got {tuple(c.shape)}"
                )
            if not torch.isfinite(c).all():
                raise DataError("controls contain NaN or inf")
            check_magnitude(c, "controls")
        for k, v in self.params.items():
            if v.ndim != 3 or tuple(v.shape[:2]) != (E, N):
                raise DataError(f"params[{k!r}] must be (E={E}, N={N}, k), got {tuple(v.shape)}")
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise DataError(f"params[{k!r}] contain NaN or inf")
            check_magnitude(v, f"params[{k!r}]")
        if tuple(self.split.shape) != (E,):
            raise DataError(f"split must be (E={E},), got {tuple(self.split.shape)}")
        if self.split.numel() and (self.split.min() < 0 or self.split.max() > 2):
            raise DataError("split values must be 0 (train), 1 (val) or 2 (test)")
        if self.agent_ids is not None and tuple(self.agent_ids.shape) != (E, N):
            raise DataError(f"agent_ids must be (E={E}, N={N}), got {tuple(self.agent_ids.shape)}")
        if self.episode_index is not None and tuple(self.episode_index.shape) != (E,):
            raise DataError(
                f"episode_index must be (E={E},), got {tuple(self.episode_index.shape)}"
            )
        if not 0 < self.dt < math.inf:
            raise DataError(f"dt must be a finite number > 0, got {self.dt}")
        if "weights" in self.params and self.weight_names:
            nw = int(self.params["weights"].shape[-1])
            if len(self.weight_names) != nw:
                raise DataError(f"{len(self.weight_names)} weight names for {nw} weights")
        json.dumps(dict(self.settings))  # must be serialisable

    @property
    def num_episodes(self) -> int:
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.states.shape[1]) - 1

    @property
    def num_agents(self) -> int:
        return int(self.states.shape[2])

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[3])

    @property
    def control_dim(self) -> int | None:
        return None if self.controls is None else int(self.controls.shape[3])

    def subset(self, index: Tensor) -> Dataset:
        """The episodes ``index`` (1-D long tensor or boolean mask)."""
        if index.dtype == torch.bool:
            index = torch.nonzero(index).flatten()
        return replace(
            self,
            states=self.states[index],
            controls=None if self.controls is None else self.controls[index],
            params={k: v[index] for k, v in self.params.items()},
            split=self.split[index],
            agent_ids=None if self.agent_ids is None else self.agent_ids[index],
            episode_index=None if self.episode_index is None else self.episode_index[index],
        )

    def split_subset(self, name: str) -> Dataset:
        """The episodes of split ``name`` ("train", "val" or "test")."""
        return self.subset(self.split == split_value(name))

    @property
    def generation(self) -> GenerationSpec | None:
        """How the data were generated (:mod:`madg.data.spec`), None for data of no
        known scenario."""
        from madg.data.spec import generation_spec

        return generation_spec(self)

    def with_split(self, name: str) -> Dataset:
        """The same episodes, all in split ``name``."""
        return replace(self, split=torch.full_like(self.split, split_value(name)))

    def concat(self, other: Dataset) -> Dataset:
        """This data set's episodes followed by ``other``'s (same agents, steps, sizes
        and parameters; controls and agent identities are kept where both have them).
        Scenario, settings and statistics are this data set's; episode indices are
        dropped (the episodes come from two runs)."""
        mine = (self.num_agents, self.horizon, self.state_dim, sorted(self.params))
        theirs = (other.num_agents, other.horizon, other.state_dim, sorted(other.params))
        if mine != theirs:
            raise DataError(f"cannot join data sets of (agents, steps, state size, parameters) "
                            f"{mine} and {theirs}")
        ctrl = None
        if self.controls is not None and other.controls is not None:
            ctrl = torch.cat([self.controls, other.controls])
        ids = None
        if self.agent_ids is not None and other.agent_ids is not None:
            ids = torch.cat([self.agent_ids, other.agent_ids])
        return replace(
            self,
            states=torch.cat([self.states, other.states]),
            controls=ctrl,
            params={k: torch.cat([v, other.params[k]]) for k, v in self.params.items()},
            split=torch.cat([self.split, other.split]),
            agent_ids=ids,
            episode_index=None,
        )

    def limit_split(self, name: str, n: int, seed: int) -> Dataset:
        """Only ``n`` episodes of split ``name`` (a seeded choice), the other splits
        unchanged, episodes in their order."""
        value = split_value(name)
        chosen = torch.nonzero(self.split == value).flatten()
        g = torch.Generator().manual_seed(seed)
        keep = chosen[torch.randperm(chosen.numel(), generator=g)[: min(n, chosen.numel())]]
        others = torch.nonzero(self.split != value).flatten()
        return self.subset(torch.sort(torch.cat([keep, others])).values)


def split_value(name: str) -> int:
    """The split value of ``name`` ("train", "val" or "test"); DataError otherwise."""
    if name not in SPLIT_NAMES:
        raise DataError(f"unknown split {name!r}; choose from {sorted(SPLIT_NAMES)}")
    return SPLIT_NAMES[name]


def _shape(x: object) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__


def check_magnitude(x: Tensor, what: str) -> None:
    """DataError when an entry of ``x`` exceeds :data:`MAX_MAGNITUDE` in magnitude."""
    if x.numel() == 0:
        return
    big = float(x.abs().max())
    if big > MAX_MAGNITUDE:
        raise DataError(f"{what} reach {big:.3g} in magnitude, above the {MAX_MAGNITUDE:g} "
                        "madg accepts (distances and costs derived from them would "
                        "overflow); check the units or rescale the data")
