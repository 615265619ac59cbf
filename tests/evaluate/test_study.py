"""The study's job machinery: merge order, ablation configs, the in-process and Dask
runners (results independent of where jobs run, a failing job stops the study)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from madg.errors import MadgError
from madg.evaluate.study import ABLATIONS, JobError, Results, RunKey, StudySettings, report_order
from madg.evaluate.study import experiments as X
from madg.evaluate.study.jobs import WORKER_MALLOC, DaskRunner, InProcess, Job
from madg.evaluate.study.results import DataKey
from madg.evaluate.study.settings import ablation_config
from madg.learn.presets import preset


def _fail(msg: str) -> None:
    raise MadgError(msg)


def _crash(msg: str) -> None:
    raise RuntimeError(msg)


def _sleep_pid(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def test_results_merge_in_key_order_is_independent_of_completion_order():
    parts = {}
    for seed in (2, 0, 1):  # "finished" out of order
        r = Results()
        r.add("madg", "ade", float(seed))
        parts[RunKey("madg", seed=seed)] = r
    merged = Results()
    for key in report_order(StudySettings(seeds=3, mairl=False, baselines=(), ablations=())):
        merged.merge(parts[key])
    assert merged.values["madg"]["ade"] == [0.0, 1.0, 2.0]
    assert merged.summary("madg", "ade") == (1.0, 1.0, 3)


def test_report_order_lists_every_job_once_in_the_reports_order():
    s = StudySettings(seeds=2, baselines=("constant_velocity", "behaviour_cloning"),
                      ablations=("no_ece",))
    keys = report_order(s)
    assert keys == [RunKey("mairl"), RunKey("madg", seed=0), RunKey("madg", seed=1),
                    RunKey("constant_velocity"), RunKey("behaviour_cloning", seed=0),
                    RunKey("behaviour_cloning", seed=1), RunKey("madg", "no_ece", 0),
                    RunKey("madg", "no_ece", 1)]
    assert len(set(keys)) == len(keys)
    assert RunKey("madg", "no_ece").label == "ablation:no_ece"
    assert RunKey("madg").label == "madg"


def test_every_ablation_resolves_to_a_training_config():
    base = preset("quick")
    for name, (_, overrides) in ABLATIONS.items():
        cfg, n_train = ablation_config(base, overrides)
        assert (n_train is not None) == ("train_episodes" in overrides), name
    cfg, _ = ablation_config(base, ABLATIONS["no_ece"][1])
    assert cfg.loss.ece == 0.0 and base.loss.ece != 0.0
    assert StudySettings(workers=1).worker_count() == 1
    with pytest.raises(MadgError):
        StudySettings(workers=-1)
    with pytest.raises(MadgError, match="unknown ablations"):
        StudySettings(ablations=("no_such_thing",))


def test_in_process_jobs_run_in_order_and_a_failure_names_its_job():
    runner = InProcess()
    runner.submit(Job(RunKey("a"), _sleep_pid, (0.0,)))
    runner.submit(Job(DataKey("circle_2"), _fail, ("boom",)))
    runner.submit(Job(RunKey("c"), _sleep_pid, (0.0,)))
    done = runner.completed()
    job, value, _ = next(done)
    assert job.key == RunKey("a") and value == os.getpid()
    with pytest.raises(JobError, match="data set of circle_2 failed: boom"):
        next(done)


def _finish_time(seconds: float) -> float:
    time.sleep(seconds)
    return time.time()


@pytest.mark.slow
def test_the_cluster_runs_the_longest_kind_of_job_first():
    """Longest-processing-time order: with the one worker busy, a learned-game job
    submitted after a forecaster job still runs before it (Job.priority)."""
    def p(*key: str) -> int:
        return Job(RunKey(*key), _finish_time).priority

    assert (p("learned_game") > p("madg") > p("recurrent_bc") > p("forecaster")
            > p("madg", "no_ece") > p("mairl"))
    runner = DaskRunner(workers=1)
    try:
        runner.submit(Job(RunKey("mairl"), _finish_time, (1.0,)))  # occupies the worker
        time.sleep(0.3)
        runner.submit(Job(RunKey("forecaster"), _finish_time, (0.0,)))
        runner.submit(Job(RunKey("learned_game"), _finish_time, (0.0,)))
        done = {job.key.method: value for job, value, _ in runner.completed()}
        # submitted together to the idle worker, the longest kind still goes first
        runner.submit(Job(RunKey("forecaster"), _finish_time, (0.0,)),
                      Job(RunKey("learned_game"), _finish_time, (0.0,)))
        together = {job.key.method: value for job, value, _ in runner.completed()}
    finally:
        runner.close()
    assert done["mairl"] < done["learned_game"] < done["forecaster"]
    assert together["learned_game"] < together["forecaster"]


@pytest.mark.slow
def test_the_cluster_holds_no_more_jobs_than_it_has_threads():
    """The jobs wait in the runner, not in a worker's queue, so the first thread to free
    takes the highest-priority job left (greedy list scheduling): a learned-game job
    submitted last starts when the first job ends."""
    runner = DaskRunner(workers=2)
    try:
        for i in range(6):
            runner.submit(Job(RunKey("forecaster", seed=i), _finish_time, (1.5,)))
        time.sleep(0.5)
        on_cluster = runner.client.processing()
        runner.submit(Job(RunKey("learned_game"), _finish_time, (0.0,)))
        done = {(job.key.method, job.key.seed): value for job, value, _ in runner.completed()}
    finally:
        runner.close()
    assert sum(len(tasks) for tasks in on_cluster.values()) == 2
    forecasters = sorted(v for (method, _), v in done.items() if method == "forecaster")
    assert forecasters[0] < done[("learned_game", 0)] < forecasters[2]


@pytest.mark.slow
def test_dask_workers_run_jobs_elsewhere_with_one_thread_and_abort_stops_them():
    before = _malloc_environ()
    runner = DaskRunner(workers=2)
    assert _malloc_environ() == before  # this process's environment is as it was
    try:
        runner.submit(Job(RunKey("pid"), _sleep_pid, (0.0,)))
        runner.submit(Job(RunKey("threads"), _threads))
        runner.submit(Job(RunKey("environ"), _malloc_environ))
        got = {job.key.method: value for job, value, _ in runner.completed()}
        assert got["pid"] != os.getpid()
        assert got["threads"] == 1  # as the former pool's workers
        # Dask's MALLOC_TRIM_THRESHOLD_=65536 is not passed on (with it a learned-game
        # training page-faulted 20x as often and took 1.6x as long), also where an
        # earlier cluster's nanny left it in this process's environment
        assert got["environ"] == WORKER_MALLOC
        runner.submit(Job(RunKey("fail"), _fail, ("in a worker",)))
        with pytest.raises(MadgError, match="job fail \\(seed 0\\) failed: in a worker$"):
            list(runner.completed())
        runner.submit(Job(RunKey("crash", seed=1), _crash, ("in a worker\nsecond line",)))
        with pytest.raises(JobError, match="crash \\(seed 1\\) failed: RuntimeError: in a "
                                           "worker$"):
            list(runner.completed())
        pids = list(runner.client.run(os.getpid).values())
        runner.submit(Job(RunKey("long"), _sleep_pid, (60.0,)))
    finally:
        t = time.perf_counter()
        runner.close(abort=True)
    assert time.perf_counter() - t < 30  # did not wait for the 60 s job
    assert len(pids) == 2
    for pid in pids:  # the workers are gone, not left behind
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def _malloc_environ() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")}


def _tiny(out: Path, **kw: object) -> StudySettings:
    return StudySettings(out=out, quick=True, mairl=False, ablations=("no_ece",),
                         baselines=("constant_velocity", "behaviour_cloning"), **kw)


def _numbers(out: Path) -> dict[str, object]:
    m = json.loads((out / "metrics.json").read_text())
    timing = ("train_seconds", "runtime_s", "fit_seconds")
    rows = [(r["method"], r["metric"], r["values"]) for r in m["rows"]
            if r["metric"] not in timing]
    return {"rows": rows, "curves": m["curves"], "targets": m["targets"], "notes": m["notes"]}


@pytest.mark.slow
def test_the_study_on_a_local_dask_cluster_gives_the_in_process_numbers(tmp_path: Path):
    from madg.evaluate.study import run_study

    here = run_study(_tiny(tmp_path / "here", workers=1), log=lambda _: None)
    there = run_study(_tiny(tmp_path / "there", workers=2), log=lambda _: None)
    a, b = _numbers(here), _numbers(there)
    assert len(a["rows"]) > 20 and {r[0] for r in a["rows"]} >= {
        "madg", "constant_velocity", "behaviour_cloning", "ablation:no_ece"}
    assert a == b


def test_a_failing_job_stops_the_study_with_its_message(tmp_path: Path, monkeypatch, capsys):
    from madg.cli.main import main

    def broken(data, s, key):
        raise RuntimeError(f"{key.method} exploded")

    monkeypatch.setattr(X, "baseline_job", broken)
    out = tmp_path / "r"
    args = ["run", "--quick", "--no-mairl", "--ablations", "--baselines", "constant_velocity",
            "--out", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["madg run: error: job constant_velocity (seed 0) failed: RuntimeError: "
                   "constant_velocity exploded"]
    assert not (out / "report.md").exists()
