"""The study's schedule: which jobs run, in which order their results are merged, and
the run from data set to report (:func:`run_study`)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import Dataset
from madg.errors import InvalidValueError
from madg.evaluate.study import experiments as X
from madg.evaluate.study.cache import JOBS_DIR, load_job, save_job, study_fingerprint
from madg.evaluate.study.jobs import Job, JobProgress, Runner, make_runner
from madg.evaluate.study.report import figures, write_report
from madg.evaluate.study.results import DataKey, Results, RunKey
from madg.evaluate.study.settings import (
    ABLATIONS,
    K_FITTED,
    SEEDED_BASELINES,
    StudySettings,
    ablation_config,
    generate_settings,
    train_configs,
    train_count,
)


def report_order(s: StudySettings) -> list[RunKey]:
    """Every job's key, in the order their results are merged (the report's order of
    methods): MA-IRL, madg's model, the baselines, the ablation variants; seeds in
    order."""
    keys = [RunKey("mairl")] if s.mairl else []
    for j in range(s.data_seeds):
        keys += _method_keys(s, j)
    for name in s.ablations:
        keys += [RunKey("madg", name, i) for i in range(s.seeds)]
    return keys


def _method_keys(s: StudySettings, data: int) -> list[RunKey]:
    """The keys of madg's model and the methods on the data set of index ``data`` (on
    the first one also the curve jobs: per method fitted for one k, each k but the
    study's)."""
    keys = [RunKey("madg", seed=i, data=data) for i in range(s.seeds)] if s.trains_madg else []
    for name in dict.fromkeys(s.baselines):
        keys += [RunKey(name, seed=i, data=data)
                 for i in range(s.seeds if name in SEEDED_BASELINES else 1)]
        if data == 0 and name in K_FITTED:
            keys += [RunKey(name, observed=kk) for kk in s.curve_ks if kk != s.observed]
    return keys


def pool_data_seeds(parts: list[Results]) -> Results:
    """One data set's results, or those of several data sets (generator seeds) pooled:
    the per-episode values of each seed concatenated over the data sets (intervals over
    the test episodes of all of them), the per-seed values of all seeds of all data sets,
    the curves, notes, stages and CPU seconds of all (the first data set's where only it
    has them: MA-IRL, the ablations, the curves against k)."""
    if len(parts) == 1:
        return parts[0]
    out = Results()
    out.merge(parts[0])
    for j, part in enumerate(parts[1:], 1):
        episodes, part_rest = part.episodes, Results(
            values=part.values, curves=part.curves, notes=part.notes, stages=part.stages,
            settings={f"{k} (data set {j})": v for k, v in part.settings.items()},
            cpu=part.cpu)
        out.merge(part_rest)
        for method, metrics in episodes.items():
            mine = out.episodes.setdefault(method, {})
            for metric, per_seed in metrics.items():
                have = mine.get(metric)
                if have is None or len(have) != len(per_seed):
                    mine[metric] = [list(v) for v in per_seed]  # only this data set has it
                    continue
                mine[metric] = [a + b for a, b in zip(have, per_seed, strict=True)]
    return out


def _own_data(s: StudySettings, name: str) -> Any | None:
    """The generation settings of an ablation's own (or extra) episodes, or None when
    it trains on (a part of) the study's data set."""
    ov = ABLATIONS[name][1]
    if "agents" in ov:
        return generate_settings(s, agents=int(ov["agents"]),
                                 scenario=str(ov.get("scenario", s.scenario)))
    if int(ov.get("train_episodes", 0)) > s.episodes:
        return generate_settings(s, episodes=int(ov["train_episodes"]) - train_count(s),
                                 seed=s.seed + 100_003)
    return None


def check_output_dir(out: Path, overwrite: bool) -> None:
    """One-line errors, before any work: ``out`` is a file, lies below a file, or is a
    non-empty directory without ``overwrite``."""
    from madg.errors import InvalidValueError

    if out.exists() and not out.is_dir():
        raise InvalidValueError(f"--out {out} is an existing file, not a directory")
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InvalidValueError(f"--out {out}: {parent} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; pass --overwrite to replace it")


def run_study(settings: StudySettings, log: Callable[[str], None] = print) -> Path:
    """Run the whole study and write the report; returns the report directory.

    Every training run (per method, variant and seed), baseline and extra data set is an
    independent job (:mod:`madg.evaluate.study.jobs`): on an embedded Dask cluster with
    ``workers`` > 1, on the cluster at ``scheduler``, else in this process; their results
    are merged in :func:`report_order`, so the report does not depend on where or when a
    job ran."""
    s = settings.resolved()
    from madg.data.generate import resolve

    _check_ks(s, resolve(generate_settings(s)).config.horizon)  # before any work
    out = Path(s.out)
    check_output_dir(out, s.overwrite or s.resume)
    if out.exists() and any(out.iterdir()) and not s.resume:
        for sub in ("runs", "figures", "data", JOBS_DIR):
            shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    torch.manual_seed(s.seed)
    runner = make_runner(s.worker_count(), s.scheduler)
    try:
        data, t_data, results, reused, missing = _run_jobs(s, out, runner, t0)
    except BaseException:
        runner.close(abort=True)
        raise
    runner.close()
    parts = [Results() for _ in range(s.data_seeds)]
    parts[0].stages["study data set"] = t_data
    for key in report_order(s):
        if key in results:
            parts[key.data].merge(results[key])
    res = pool_data_seeds(parts)
    seconds = time.perf_counter() - t0
    res.stages["all jobs (wall)"] = seconds
    if reused:
        res.notes.append(
            f"Resumed: {len(reused)} of {len(results)} jobs' results were read from "
            f"{out / JOBS_DIR} (an earlier run of the same settings and source; they had "
            f"taken {sum(reused.values()):.0f} s of job wall time there); the "
            f"{seconds:.0f} s of this report are this run's only.")
        log(f"madg run: {len(reused)} of {len(results)} jobs reused from {out / JOBS_DIR}")
    if missing:
        names = ", ".join(k.job_name for k in missing)
        res.notes.append(f"Report only: {len(missing)} of {len(missing) + len(results)} "
                         f"jobs had not finished in {out / JOBS_DIR} and are missing from "
                         f"this report: {names}.")
        log(f"madg run: report only: {len(missing)} jobs missing ({names})")
    main_runs = sorted((out / "runs").glob("madg-seed*"))
    figures(data, out, res, main_runs[:1])
    write_report(s, out, res, seconds, data, parts if len(parts) > 1 else None)
    log(f"madg run: report written to {out} in {seconds:.0f} s")
    return out


def _run_jobs(s: StudySettings, out: Path, runner: Runner, t0: float
              ) -> tuple[Dataset, float, dict[RunKey, Results], dict[RunKey, float],
                         list[RunKey]]:
    """Submit every job of the study and run them to the end; returns the study's data
    set, the seconds until it was ready, each job's results, the jobs reused from
    OUT/jobs (``resume``) with the seconds they had taken, and (``report_only``) the jobs
    neither reused nor run. Every finished job's results are kept in OUT/jobs as it
    ends (:mod:`madg.evaluate.study.cache`)."""
    cfgs = train_configs(s)
    results: dict[RunKey, Results] = {}
    reused: dict[RunKey, float] = {}
    missing: list[RunKey] = []
    study = study_fingerprint(s)

    def cached(key: RunKey) -> bool:
        """Whether ``key``'s results were reused from an earlier run (``resume``)."""
        if key in reused:
            return True
        got = load_job(out, key, study) if s.resume else None
        if got is not None:
            results[key], reused[key] = got
        return got is not None

    with JobProgress() as progress:
        pending: list[Job] = []

        def submit(key: RunKey | DataKey, fn: Callable[..., Any], *args: Any) -> None:
            if isinstance(key, RunKey) and cached(key):
                return
            if s.report_only:  # nothing runs; an ablation's own data set is not made,
                if isinstance(key, DataKey):  # so its trainings are missing too
                    missing.extend(k for i in range(s.seeds)
                                   if not cached(k := RunKey("madg", key.variant, i)))
                else:
                    missing.append(key)
                return
            pending.append(Job(key, fn, args))
            progress.added()

        def flush() -> None:
            """Hand the jobs submitted since the last flush to the runner together (so
            a free worker takes the longest of them, not the first made)."""
            runner.submit(*pending)
            pending.clear()

        def trainings(d: Dataset, cfg: Any, method: str, variant: str | None = None,
                      full: bool = False) -> None:
            for i in range(s.seeds):
                key = RunKey(method, variant, i)
                submit(key, X.madg_job, d, s, out, cfg, key, full)

        # Jobs needing no study data first, so the workers start while it is generated.
        if s.mairl:
            submit(RunKey("mairl"), X.mairl_job, s)
        for name in s.ablations:
            gs = _own_data(s, name)
            if gs is not None and not all(cached(RunKey("madg", name, i))
                                          for i in range(s.seeds)):
                submit(DataKey(name), X.generate_job, gs)
        flush()
        progress.stage("generating the study's data set")
        data = X.study_data(s, out)
        t_data = time.perf_counter() - t0
        for j in range(s.data_seeds):
            d_j = data if j == 0 else X.study_data(s, out, j)
            for key in _method_keys(s, j):
                if key.method == "madg":
                    submit(key, X.madg_job, d_j, s, out, cfgs["main"], key, True)
                elif key.method == "prototype":
                    submit(key, X.madg_job, d_j, s, out, cfgs["prototype"], key, False)
                elif key.observed is not None:
                    submit(key, X.curve_job, d_j, s, key)
                else:
                    submit(key, X.baseline_job, d_j, s, key)
        for name in s.ablations:
            cfg, n_train = ablation_config(cfgs["ablation"], ABLATIONS[name][1], train_count(s))
            if _own_data(s, name) is not None:
                continue  # submitted when its own data set is ready
            abl = data.limit_split("train", n_train, s.seed + 7919) if n_train else data
            trainings(abl, cfg, "madg", name)
        flush()
        progress.stage(f"running {progress.total} jobs ({runner.description})")
        for job, value, seconds in runner.completed():
            progress.finished(job, seconds)
            if isinstance(job.key, RunKey):
                results[job.key] = value
                save_job(out, job.key, value, seconds, study)
                continue
            # An extra data set is ready: train its ablation on it.
            name = job.key.variant
            cfg, _ = ablation_config(cfgs["ablation"], ABLATIONS[name][1], train_count(s))
            own = "agents" in ABLATIONS[name][1]
            d = value if own else data.concat(value.with_split("train"))
            trainings(d, cfg, "madg", name)
            flush()
    return data, t_data, results, reused, missing


def _check_ks(s: StudySettings, horizon: int) -> None:
    """The study's k leaves steps to predict in episodes of ``horizon`` steps (a one-line
    error before any work; the curves' and the adaptation's ks are filtered to 1..T-1,
    as ``--full``'s defaults may exceed a short horizon)."""
    if not 1 <= s.observed < horizon:
        raise InvalidValueError(f"--observed {s.observed} must be in 1..{horizon - 1}: the "
                                f"study's episodes have T={horizon} steps")
