"""Generation: reproducibility (same seed, same bytes), shards equal to one run, the
split, the dynamics of the stored episodes, and the handling of non-converged solves."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import pytest
import torch

from madg.data import Dataset, GenerateSettings, generate, merge, save
from madg.data.generate import (
    episode_draws,
    episode_noise,
    parse_shard,
    resolve,
    shard_range,
    split_assignment,
)
from madg.errors import DataError, MadgError
from madg.game.dynamics import DoubleIntegrator


@pytest.fixture
def SMALL(small_settings: GenerateSettings) -> GenerateSettings:
    return small_settings


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_same(a: Dataset, b: Dataset) -> None:
    assert torch.equal(a.states, b.states)
    assert a.controls is not None and b.controls is not None
    assert torch.equal(a.controls, b.controls)
    assert a.params.keys() == b.params.keys()
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k])
    assert torch.equal(a.split, b.split)
    assert a.episode_index is not None and b.episode_index is not None
    assert torch.equal(a.episode_index, b.episode_index)
    assert dict(a.stats) == dict(b.stats)
    assert dict(a.settings) == dict(b.settings)


def test_same_seed_same_file_contents(small_crossing, tmp_path, SMALL):
    again = generate(SMALL)
    save(small_crossing, tmp_path / "a.h5")
    save(again, tmp_path / "b.h5")
    assert _digest(tmp_path / "a.h5") == _digest(tmp_path / "b.h5")


def test_different_seeds_differ(small_crossing, SMALL):
    other = generate(replace(SMALL, seed=4))
    assert not torch.allclose(small_crossing.states[:, 0], other.states[:, 0])
    assert not torch.allclose(small_crossing.params["weights"], other.params["weights"])


def test_shards_merge_to_the_one_run_result(small_crossing, tmp_path, SMALL):
    shards = [generate(replace(SMALL, shard=f"{i}/3")) for i in (2, 0, 1)]
    assert [s.num_episodes for s in shards] == [3, 3, 3]
    assert shards[1].episode_index.tolist() == [0, 1, 2]
    merged = merge(shards)
    _assert_same(merged, small_crossing)
    save(merged, tmp_path / "merged.h5")
    save(small_crossing, tmp_path / "one.h5")
    assert _digest(tmp_path / "merged.h5") == _digest(tmp_path / "one.h5")
    # Batches of any size give the same episodes (the solver treats games independently).
    _assert_same(generate(replace(SMALL, batch_size=4)), small_crossing)


def test_merge_refuses_overlaps_and_foreign_shards(small_crossing, SMALL):
    s0 = generate(replace(SMALL, shard="0/3"))
    with pytest.raises(DataError, match="overlap"):
        merge([s0, s0])
    other = generate(replace(SMALL, shard="1/3", seed=5))
    with pytest.raises(DataError, match="not made by the same run"):
        merge([s0, other])


def test_episode_draws_do_not_depend_on_the_batch():
    u_all, ids_all = episode_draws(7, range(10), 5, 6, 2)
    u_sub, ids_sub = episode_draws(7, [3, 8], 5, 6, 2)
    assert torch.equal(u_all[[3, 8]], u_sub)
    assert ids_all is not None and ids_sub is not None
    assert torch.equal(ids_all[[3, 8]], ids_sub)
    e_all, _ = episode_noise(7, range(10), 4, 2, 4, False)
    e_sub, _ = episode_noise(7, [3, 8], 4, 2, 4, False)
    assert torch.equal(e_all[[3, 8]], e_sub)
    assert not torch.equal(e_all[3], e_all[8])


def test_split_is_seeded_by_episode_with_the_requested_fractions():
    s = split_assignment(0, 500, (0.8, 0.1, 0.1))
    assert torch.bincount(s, minlength=3).tolist() == [400, 50, 50]
    assert torch.equal(s, split_assignment(0, 500, (0.8, 0.1, 0.1)))
    assert not torch.equal(s, split_assignment(1, 500, (0.8, 0.1, 0.1)))
    # Not a block layout: test episodes are spread over the run.
    test_idx = torch.nonzero(s == 2).flatten()
    assert test_idx.min() < 100 and test_idx.max() > 400


def test_stored_states_follow_the_dynamics_of_the_stored_controls(small_crossing):
    ds = small_crossing
    dyn = DoubleIntegrator(ds.dt)
    nxt = dyn(ds.states[:, :-1], ds.controls)
    torch.testing.assert_close(nxt, ds.states[:, 1:], rtol=0, atol=1e-12)
    # Starts match the goals' geometry: the agents start on opposite sides of the crossing.
    g = ds.params["goal"]
    assert ds.params["weights"].shape == (ds.num_episodes, 2, 3)
    assert ((g - ds.states[:, 0, :, :2]).norm(dim=-1) > 5.5).all()


def test_sampling_mean_is_deterministic_and_ece_adds_noise(small_crossing, SMALL):
    mean = generate(replace(SMALL, sampling="mean", episodes=3))
    tau0 = generate(replace(SMALL, temperature=0.0, episodes=3))
    assert torch.equal(mean.controls, tau0.controls)
    ece = small_crossing.subset(torch.arange(3))
    dev = (ece.controls - mean.controls).pow(2).mean().sqrt()
    # tau = 0.2 and a control Hessian of about 2 * 0.4: a standard deviation near 0.5.
    assert 0.1 < float(dev) < 1.5
    hot = generate(replace(SMALL, temperature=0.8, episodes=3))
    assert float((hot.controls - mean.controls).pow(2).mean().sqrt()) > 1.5 * float(dev)


def test_non_converged_episodes_are_dropped_and_counted(SMALL):
    few = replace(SMALL, max_iterations=16, retries=0)
    ds = generate(few)
    gen = ds.stats["generation"]
    assert gen["dropped"] > 0
    assert gen["generated"] + gen["dropped"] == gen["requested"] == SMALL.episodes
    assert not set(gen["dropped_episodes"]) & set(ds.episode_index.tolist())
    # A retry with more iterations rescues them.
    again = generate(replace(few, retries=1))
    g2 = again.stats["generation"]
    assert g2["retried"] >= gen["dropped"] and g2["dropped"] < gen["dropped"]


def test_no_converged_episode_is_an_error(SMALL):
    with pytest.raises(DataError, match="no episode converged"):
        generate(replace(SMALL, episodes=2, max_iterations=1, retries=0))


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"scenario": "nope"}, "unknown scenario 'nope'"),
        ({"episodes": 0}, "episodes must be >= 1"),
        ({"agents": 9}, "crossing: num_agents must be 2 to 8"),
        ({"scenario": "circle", "agents": 1}, "num_agents must be 2 to 16"),
        ({"scenario": "maxent-madg", "agents": 4}, "num_agents must be one of"),
        ({"options": '{"path_lenght": [1, 2]}'}, "no parameter 'path_lenght'"),
        ({"options": '{"path_length": [5, 2]}'}, "low <= high"),
        ({"options": "{not json"}, "options must be a JSON object"),
        ({"split": (0.5, 0.2, 0.2)}, "sum to 1"),
        ({"shard": "3/2"}, "shard must be I/N"),
        ({"shard": "a/b"}, "shard must be I/N"),
        ({"episodes": 2, "shard": "0/3"}, "more shards than episodes"),
        ({"population": 1}, "population must have at least"),
        ({"scenario": "maxent-madg", "population": 4}, "fixed weights"),
        ({"temperature": -1.0}, "temperature must be >= 0"),
        ({"dt": 0.0}, "dt must be > 0"),
    ],
)
def test_impossible_settings_are_refused_in_one_line(kw, message):
    with pytest.raises(MadgError, match=message) as e:
        resolve(GenerateSettings(**kw))
    assert "\n" not in str(e.value)


def test_shard_ranges_partition_the_run():
    assert parse_shard(None) == (0, 1)
    parts = [shard_range(10, f"{i}/3") for i in range(3)]
    assert [list(p) for p in parts] == [[0, 1, 2], [3, 4, 5], [6, 7, 8, 9]]


def test_noise_free_rollout_is_the_solvers_nominal_trajectory(SMALL):
    """With sampling "mean" the closed-loop rollout of the feedback policy reproduces the
    solver's own nominal trajectory (an independent computation of the same episodes)."""
    from madg.solve import SolverSettings, solve_game

    s = replace(SMALL, episodes=3, sampling="mean")
    ds = generate(s)
    plan = resolve(s)
    u, _ = episode_draws(s.seed, range(3), plan.scenario.draws(plan.config), None, 2)
    ep = plan.scenario.build(plan.config, u, None, plan.config.horizon)
    sol = solve_game(ep.game, ep.x0, SolverSettings(tolerance=s.tolerance, temperature=0.0),
                     warm_start=ep.warm_starts[0])
    assert bool(sol.converged.all())
    torch.testing.assert_close(ds.states.reshape(3, s.horizon + 1, 8), sol.states,
                               atol=1e-9, rtol=0)


@pytest.mark.parametrize(
    ("scenario", "mode"), [("maxent-madg", "full"), ("crossing", "receding")]
)
def test_every_scenario_runs_in_both_modes(scenario, mode):
    ds = generate(GenerateSettings(scenario=scenario, mode=mode, episodes=2, horizon=8,
                                   window=5, seed=0))
    assert ds.num_episodes == 2 and ds.settings["generate"]["mode"] == mode
    assert ds.stats["generation"]["dropped"] == 0
