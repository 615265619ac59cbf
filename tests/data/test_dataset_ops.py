"""Data-set operations: joining data sets, relabelling and limiting a split."""

from __future__ import annotations

import pytest
import torch

from madg.data.dataset import TEST, TRAIN, VAL, Dataset
from madg.errors import MadgError

F64 = torch.float64


def _data(episodes: int, split: list[int], agents: int = 2, seed: int = 0) -> Dataset:
    g = torch.Generator().manual_seed(seed)
    return Dataset(
        states=torch.randn(episodes, 6, agents, 4, generator=g, dtype=F64),
        controls=torch.randn(episodes, 5, agents, 2, generator=g, dtype=F64),
        params={"goal": torch.randn(episodes, agents, 2, generator=g, dtype=F64)},
        split=torch.tensor(split),
        dt=0.1,
        episode_index=torch.arange(episodes),
    )


def test_concat_of_extra_training_episodes_adds_training_episodes_only():
    data = _data(6, [0, 0, 0, 1, 2, 2])
    extra = _data(4, [1, 2, 0, 0], seed=3)
    both = data.concat(extra.with_split("train"))
    assert both.num_episodes == 10
    assert int((both.split == TRAIN).sum()) == 3 + 4
    torch.testing.assert_close(both.states[:6], data.states)
    torch.testing.assert_close(both.states[6:], extra.states)
    torch.testing.assert_close(both.params["goal"][6:], extra.params["goal"])
    assert torch.equal(both.split[:6], data.split)  # val and test unchanged
    assert both.episode_index is None  # the episodes come from two runs
    assert both.controls is not None and both.controls.shape[0] == 10
    with pytest.raises(MadgError, match="cannot join"):
        data.concat(_data(2, [0, 0], agents=3))


def test_limit_split_keeps_a_seeded_choice_of_one_split_and_the_others():
    data = _data(10, [0, 0, 0, 0, 0, 0, 1, 2, 0, 2])
    small = data.limit_split("train", 3, seed=5)
    assert int((small.split == TRAIN).sum()) == 3
    assert int((small.split == VAL).sum()) == 1 and int((small.split == TEST).sum()) == 2
    assert bool((small.episode_index[1:] > small.episode_index[:-1]).all())  # in order
    again = data.limit_split("train", 3, seed=5)
    assert torch.equal(small.episode_index, again.episode_index)
    other = data.limit_split("train", 3, seed=6)
    assert not torch.equal(small.episode_index, other.episode_index)
    assert data.limit_split("train", 100, seed=5).num_episodes == 10
    with pytest.raises(MadgError, match="unknown split"):
        data.limit_split("training", 3, seed=5)
