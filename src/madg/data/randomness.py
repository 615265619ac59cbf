"""The random draws of data generation, each from a generator seeded by a hash of
(seed, stream, index): an episode's scenario draws, agent identities and simulation
noise, the identities' weights and the train/validation/test split. Neighbouring
episodes get unrelated streams, and an episode's numbers do not depend on its batch."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch
from torch import Tensor

from madg.data.dataset import TEST, TRAIN, VAL


def stream_seed(seed: int, stream: str, index: int) -> int:
    """A 64-bit generator seed for item ``index`` of ``stream`` under ``seed`` (a hash, so
    neighbouring episodes get unrelated streams)."""
    h = hashlib.blake2b(f"madg/{stream}/{seed}/{index}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little")


def seeded_generator(seed: int, stream: str, index: int) -> torch.Generator:
    """A CPU generator seeded for item ``index`` of ``stream`` (:func:`stream_seed`)."""
    return torch.Generator().manual_seed(stream_seed(seed, stream, index))


def episode_draws(
    seed: int, episodes: Sequence[int], draws: int, population: int | None, num_agents: int
) -> tuple[Tensor, Tensor | None]:
    """Per-episode uniforms (B, draws) and agent identities (B, N) (distinct identities
    per episode, uniform over the population) or None."""
    us, ids = [], []
    for e in episodes:
        g = seeded_generator(seed, "episode", e)
        us.append(torch.rand(draws, generator=g, dtype=torch.float64))
        if population is not None:
            ids.append(torch.randperm(population, generator=g)[:num_agents])
    u = torch.stack(us) if us else torch.zeros(0, draws, dtype=torch.float64)
    return u, (torch.stack(ids) if population is not None else None)


def identity_uniforms(seed: int, population: int, k: int = 3) -> Tensor:
    """Uniforms (P, k) that fix the weights of each identity of a population."""
    return torch.stack(
        [torch.rand(k, generator=seeded_generator(seed, "identity", p), dtype=torch.float64)
         for p in range(population)]
    )


def episode_noise(
    seed: int, episodes: Sequence[int], steps: int, controls: int, states: int, process: bool
) -> tuple[Tensor, Tensor | None]:
    """Standard normal control noise (B, T, M) and process noise (B, T, n) or None."""
    eps, proc = [], []
    for e in episodes:
        g = seeded_generator(seed, "noise", e)
        eps.append(torch.randn(steps, controls, generator=g, dtype=torch.float64))
        if process:
            proc.append(torch.randn(steps, states, generator=g, dtype=torch.float64))
    return torch.stack(eps), (torch.stack(proc) if process else None)


def split_assignment(seed: int, episodes: int, fractions: Sequence[float]) -> Tensor:
    """Split (E,) of all episodes of a run: a seeded permutation puts round(f_train E)
    episodes in train, round(f_val E) in val and the rest in test."""
    perm = torch.randperm(episodes, generator=seeded_generator(seed, "split", 0))
    rank = torch.empty_like(perm)
    rank[perm] = torch.arange(episodes)
    n_train = round(fractions[0] * episodes)
    n_val = round(fractions[1] * episodes)
    split = torch.full((episodes,), TEST, dtype=torch.int64)
    split[rank < n_train + n_val] = VAL
    split[rank < n_train] = TRAIN
    return split
