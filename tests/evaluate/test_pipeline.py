"""The study's job machinery: worker pool, merge order, extra training episodes."""

from __future__ import annotations

import os
import time
from concurrent.futures import wait

import pytest
import torch

from madg.data.dataset import TRAIN
from madg.errors import MadgError
from madg.evaluate.pipeline import (
    ABLATIONS,
    Results,
    StudySettings,
    _ablation_config,
    _Jobs,
    _with_training,
)
from madg.learn.presets import preset
from madg.testing import straight_line_data


def _fail(msg: str) -> None:
    raise MadgError(msg)


def _sleep_pid(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def test_results_merge_in_key_order_is_independent_of_completion_order():
    parts = {}
    for seed in (2, 0, 1):  # "finished" out of order
        r = Results()
        r.add("madg", "ade", float(seed))
        parts[(0, seed)] = r
    merged = Results()
    for key in sorted(parts):
        merged.merge(parts[key])
    assert merged.values["madg"]["ade"] == [0.0, 1.0, 2.0]
    assert merged.summary("madg", "ade") == (1.0, 1.0, 3)


def test_with_training_adds_training_episodes_only():
    data = straight_line_data(episodes=6, split=[0, 0, 0, 1, 2, 2])
    extra = straight_line_data(episodes=4, seed=3, split=[1, 2, 0, 0])
    both = _with_training(data, extra)
    assert both.num_episodes == 10
    assert int((both.split == TRAIN).sum()) == 3 + 4
    torch.testing.assert_close(both.states[:6], data.states)
    assert torch.equal(both.split[:6], data.split)  # val and test unchanged
    with pytest.raises(MadgError):
        _with_training(data, straight_line_data(episodes=2, agents=3))


def test_every_ablation_resolves_to_a_training_config():
    base = preset("quick")
    for name, (_, overrides) in ABLATIONS.items():
        cfg, n_train = _ablation_config(base, overrides)
        assert (n_train is not None) == ("train_episodes" in overrides), name
    cfg, _ = _ablation_config(base, ABLATIONS["no_ece"][1])
    assert cfg.loss.ece == 0.0 and base.loss.ece != 0.0
    assert StudySettings(workers=1).worker_count() == 1
    with pytest.raises(MadgError):
        StudySettings(workers=-1)


def test_in_process_jobs_raise_at_once():
    jobs = _Jobs(1)
    with pytest.raises(MadgError, match="boom"):
        jobs.submit(_fail, "boom")
    assert jobs.wait_first([jobs.submit(_sleep_pid, 0.0)])[0].result() == os.getpid()


@pytest.mark.slow
def test_worker_pool_runs_jobs_elsewhere_and_abort_stops_them():
    jobs = _Jobs(2)
    try:
        fut = jobs.submit(_sleep_pid, 0.0)
        assert fut.result(timeout=120) != os.getpid()
        failing = jobs.submit(_fail, "in a worker")
        with pytest.raises(MadgError, match="in a worker"):
            failing.result(timeout=120)
        long = jobs.submit(_sleep_pid, 60.0)
        procs = list(jobs.pool._processes.values())
    finally:
        t = time.perf_counter()
        jobs.close(abort=True)
    assert time.perf_counter() - t < 30  # did not wait for the 60 s job
    assert all(not p.is_alive() for p in procs)
    # The pool marks the killed job's future broken from its manager thread: give it a
    # moment (it must not wait for the 60 s job).
    wait([long], timeout=20)
    assert long.cancelled() or long.done()
