"""Joining the shards of one generation run (``madg merge``) into the data set the whole
run makes."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.data.generate import with_stats
from madg.errors import DataError


def _ranges_union(ranges: Sequence[Sequence[int]]) -> list[list[int]]:
    out: list[list[int]] = []
    for a, b in sorted((int(r[0]), int(r[1])) for r in ranges):
        if out and a < out[-1][1]:
            raise DataError(f"shards overlap: episodes {a}..{min(b, out[-1][1]) - 1} appear twice")
        if out and a == out[-1][1]:
            out[-1][1] = b
        else:
            out.append([a, b])
    return out


def merge(datasets: Sequence[Dataset]) -> Dataset:
    """Join shards of one run (same scenario, settings except the shard, and seed) into
    the data set the whole run makes: episodes ordered by ``episode_index``, statistics
    recomputed and generation counts summed."""
    if not datasets:
        raise DataError("nothing to merge")
    first = datasets[0]

    def key(d: Dataset) -> str:
        st = json.loads(json.dumps(dict(d.settings)))
        st.get("generate", {}).pop("shard", None)
        return json.dumps(
            [st, d.scenario, d.dynamics, d.dt, d.seed, list(d.weight_names), d.num_agents,
             d.horizon, d.state_dim, d.control_dim, sorted(d.params),
             d.agent_ids is None],
            sort_keys=True,
        )

    k0 = key(first)
    for i, d in enumerate(datasets[1:], start=1):
        if key(d) != k0:
            raise DataError(f"shard {i} was not made by the same run as shard 0 (settings, "
                            "scenario, seed or shapes differ)")
        if d.episode_index is None:
            raise DataError(f"shard {i} has no episode_index; only generated shards merge")
    if first.episode_index is None:
        raise DataError("shard 0 has no episode_index; only generated shards merge")
    gens = [dict(d.stats.get("generation", {})) for d in datasets]
    ranges = _ranges_union([r for g in gens for r in g.get("episode_ranges", [])])
    index = torch.cat([d.episode_index for d in datasets if d.episode_index is not None])
    if index.unique().numel() != index.numel():
        raise DataError("shards overlap: some episodes appear twice")
    order = torch.argsort(index)

    def cat(xs: list[Tensor]) -> Tensor:
        return torch.cat(xs)[order]

    controls = None if first.controls is None else cat([d.controls for d in datasets])  # type: ignore[misc]
    ds = replace(
        first,
        states=cat([d.states for d in datasets]),
        controls=controls,
        params={k: cat([d.params[k] for d in datasets]) for k in first.params},
        split=cat([d.split for d in datasets]),
        agent_ids=None if first.agent_ids is None else cat([d.agent_ids for d in datasets]),  # type: ignore[misc]
        episode_index=index[order],
        settings=_without_shard(first.settings),
    )
    generation: dict[str, Any] = {
        "requested": sum(int(g.get("requested", 0)) for g in gens),
        "generated": ds.num_episodes,
        "dropped": sum(int(g.get("dropped", 0)) for g in gens),
        "dropped_episodes": sorted(e for g in gens for e in g.get("dropped_episodes", [])),
        "retried": sum(int(g.get("retried", 0)) for g in gens),
        "converged_first_try": sum(int(g.get("converged_first_try", 0)) for g in gens),
        "solver_iterations": sum(int(g.get("solver_iterations", 0)) for g in gens),
        "episode_ranges": ranges,
    }
    return with_stats(ds, generation)


def _without_shard(settings: Mapping[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(dict(settings)))
    if "generate" in out:
        out["generate"]["shard"] = None
    return out


def expected_episodes(ds: Dataset) -> int | None:
    """The number of episodes of the whole run ``ds`` comes from (None if unknown)."""
    try:
        return int(ds.settings["generate"]["episodes"])
    except (KeyError, TypeError, ValueError):
        return None
