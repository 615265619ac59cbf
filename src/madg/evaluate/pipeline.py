"""The one-command study (``madg run``): data, model, baselines, evaluation, ablations,
and the report.

Steps, each reported on the console with a progress display:

1. generate the study's data set (default: 500 ``crossing`` episodes, seeded);
2. train madg's model over ``seeds`` seeds; for every seed fit the held-out (test)
   agents' embeddings online on the first k steps with frozen networks and predict the
   rest (the protocol of :mod:`madg.evaluate.protocol`); also the mean embedding (no
   adaptation), the in-sample setting and the embedding probe;
3. the baselines: constant velocity, behaviour cloning (per seed), the true-cost oracle,
   the paper's prototype preset (per seed), and MA-IRL on the prior work's
   ``maxent-madg`` demonstrations (weight recovery, cosine similarity);
4. ablations: every variant trained and evaluated over the same seeds;
5. ``report/``: ``report.md`` (settings, tables of every metric for every method, the
   ablation table, the targets and whether they are met), ``metrics.json`` (every number
   of those tables: method, metric, mean, std, seeds), ``settings.json`` and figures.

No number is tuned on the test split: training uses train/val only; the test split is
touched once per method, by the protocol.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import TEST, TRAIN, Dataset
from madg.errors import DataError, MadgError

#: Ablation variants of the default study: name -> (description, TrainConfig overrides).
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "no_ece": ("ECE loss off", {"loss.ece": 0.0}),
    "no_entropy": ("entropy (log-det) term off", {"loss.entropy": 0.0}),
    "no_acceleration": ("acceleration loss off", {"loss.acceleration": 0.0}),
    "no_embedding_loss": ("embedding loss off", {"loss.embedding": 0.0}),
    "no_dynamics": ("dynamics loss off", {"loss.dynamics": 0.0}),
    "exact_logdet": ("exact log-determinant", {"loss.logdet": "exact"}),
    "known_dynamics": ("known dynamics instead of DynamicsNet", {"model.dynamics": "known"}),
    "embedding_2": ("embedding size 2", {"model.embedding_dim": 2}),
    "embedding_16": ("embedding size 16", {"model.embedding_dim": 16}),
    "episodes_50": ("50 training episodes", {"train_episodes": 50}),
    "episodes_100": ("100 training episodes", {"train_episodes": 100}),
    "episodes_2000": ("2000 training episodes (1600 more, same test split)",
                      {"train_episodes": 2000}),
    # The crossing has two agents by construction; agent counts are compared on the
    # circle scenario (same costs and weight ranges), each with its own data set.
    "circle_2": ("circle scenario, 2 agents (own data set)", {"scenario": "circle", "agents": 2}),
    "circle_3": ("circle scenario, 3 agents (own data set)", {"scenario": "circle", "agents": 3}),
}

DEFAULT_ABLATIONS = tuple(ABLATIONS)


@dataclass(frozen=True)
class StudySettings:
    """Settings of ``madg run`` (a config file given with ``--config`` overrides these)."""

    out: Path = Path("report")
    """Report directory (the data set and runs go below it)."""
    seed: int = 0
    """Seed of the data set; model seeds are seed, seed+1, ..."""
    seeds: int = 3
    """Seeds per trained method and ablation (mean and standard deviation over them)."""
    scenario: str = "crossing"
    """Scenario of the study's data set."""
    episodes: int = 500
    """Episodes of the study's data set (split 80/10/10 by episode)."""
    agents: int | None = None
    """Agents per episode (None: the scenario's default)."""
    observed: int = 10
    """k: steps observed before predicting the rest (held-out agents' embeddings are fitted
    on them)."""
    preset: str = "default"
    """Training preset of madg's model (madg.learn.presets)."""
    epochs: int = 40
    """Most epochs of each main training run (early stopping may end it sooner)."""
    ablation_epochs: int = 8
    """Most epochs of each ablation's training run."""
    patience: int = 8
    """Early-stopping patience (epochs without a better validation ADE) of the main
    runs; the validation split alone decides, the best epoch's weights are kept."""
    ablations: tuple[str, ...] = DEFAULT_ABLATIONS
    """Ablation variants (names in madg.evaluate.pipeline.ABLATIONS)."""
    adapt_steps: int = 150
    """Adam steps fitting a held-out agent's embedding."""
    adaptation_ks: tuple[int, ...] = (2, 5, 10, 20, 30)
    """Observed lengths k of the online-adaptation curve (error against k)."""
    baselines: tuple[str, ...] = ("constant_velocity", "behaviour_cloning", "oracle", "prototype")
    """Baselines evaluated on the study's data set."""
    mairl: bool = True
    """Run MA-IRL on the prior work's maxent-madg demonstrations (weight recovery)."""
    mairl_demos: int = 200
    """Demonstrations of the MA-IRL weight-recovery experiment."""
    mairl_iterations: int = 40
    """MA-IRL iterations (the prior work's schedule: agents updated in turn)."""
    quick: bool = False
    """A reduced study for smoke tests (tiny data, networks and budgets)."""
    overwrite: bool = False
    """Replace an existing report directory's contents."""
    device: str = "cpu"
    """Torch device of training."""
    workers: int = 0
    """Processes running the study's independent jobs (trainings, data sets, baselines)
    side by side, one torch thread each; 0: one per CPU core (at most 4), 1: all in this
    process."""

    def __post_init__(self) -> None:
        if self.seeds < 1 or self.episodes < 10:
            raise MadgError("a study needs seeds >= 1 and episodes >= 10")
        if self.workers < 0:
            raise MadgError(f"workers must be >= 0, got {self.workers}")
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown:
            raise MadgError(f"unknown ablations {unknown}; choose from {sorted(ABLATIONS)}")
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise MadgError(f"unknown baselines {bad}; choose from {list(BASELINES)}")

    def resolved(self) -> StudySettings:
        """The settings actually run (``quick`` shrinks every budget)."""
        if not self.quick:
            return self
        return replace(
            self,
            seeds=1,
            episodes=min(self.episodes, 40),
            epochs=min(self.epochs, 2),
            ablation_epochs=min(self.ablation_epochs, 1),
            ablations=self.ablations[:1],
            adapt_steps=min(self.adapt_steps, 10),
            adaptation_ks=tuple(k for k in self.adaptation_ks if k <= 10)[:2] or (5,),
            mairl_demos=min(self.mairl_demos, 6),
            mairl_iterations=min(self.mairl_iterations, 3),
            preset="quick" if self.preset == "default" else self.preset,
            workers=1,
        )

    def worker_count(self) -> int:
        import os

        return self.workers or max(1, min(4, os.cpu_count() or 1))


BASELINES = ("constant_velocity", "behaviour_cloning", "oracle", "prototype", "mairl_goal")


def load_study_config(path: Path) -> dict[str, Any]:
    """Overrides of :class:`StudySettings` from a JSON or TOML file."""
    if not path.is_file():
        raise MadgError(f"config file {path} does not exist")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except Exception as e:  # noqa: BLE001 - any parse error is the file's
        raise MadgError(f"cannot parse config file {path}: {e}") from None
    if not isinstance(data, dict):
        raise MadgError(f"config file {path} must hold a table/object of settings")
    names = {f.name for f in fields(StudySettings)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MadgError(f"config file {path}: unknown settings {unknown}")
    out = dict(data)
    for k in ("ablations", "adaptation_ks", "baselines"):
        if k in out:
            out[k] = tuple(out[k])
    if "out" in out:
        out["out"] = Path(out["out"])
    return out


# ---- results -----------------------------------------------------------------------------
@dataclass
class Results:
    """Per method, per metric, the values over seeds (filled as the study runs)."""

    values: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    curves: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    stages: dict[str, float] = field(default_factory=dict)
    """Wall-clock seconds of each stage of the study."""

    def merge(self, other: Results) -> None:
        """Append another job's values, curves, notes and stage times."""
        for method, ms in other.values.items():
            for metric, vals in ms.items():
                self.values.setdefault(method, {}).setdefault(metric, []).extend(vals)
        for method, cs in other.curves.items():
            for name, curves in cs.items():
                self.curves.setdefault(method, {}).setdefault(name, []).extend(curves)
        self.notes.extend(other.notes)
        self.stages.update(other.stages)

    def add(self, method: str, metric: str, value: float | None) -> None:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return
        self.values.setdefault(method, {}).setdefault(metric, []).append(float(value))

    def add_curve(self, method: str, name: str, curve: Sequence[float]) -> None:
        self.curves.setdefault(method, {}).setdefault(name, []).append([float(v) for v in curve])

    def summary(self, method: str, metric: str) -> tuple[float, float, int] | None:
        vals = self.values.get(method, {}).get(metric)
        if not vals:
            return None
        sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
        return statistics.fmean(vals), sd, len(vals)

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for method, ms in self.values.items():
            for metric, vals in ms.items():
                s = self.summary(method, metric)
                assert s is not None
                out.append({"method": method, "metric": metric, "mean": s[0], "std": s[1],
                            "seeds": s[2], "values": vals})
        return out


def _record_eval(res: Results, method: str, ev: Any) -> None:
    m = ev.metrics()
    for k in ("ade", "fde", "collision_rate", "goal_reach_rate", "min_distance_w1"):
        res.add(method, k, m.get(k))
    for i, v in enumerate(m.get("ade_per_agent", [])):
        res.add(method, f"ade_agent{i}", v)
    res.add(method, "data_collision_rate", m.get("data_collision_rate"))
    res.add_curve(method, "error_by_horizon", m.get("error_by_horizon", []))


# ---- the study --------------------------------------------------------------------------
def run_study(settings: StudySettings, log: Callable[[str], None] = print) -> Path:
    """Run the whole study and write the report; returns the report directory.

    Every training run (per method, variant and seed), baseline and extra data set is an
    independent job; with ``workers`` > 1 they run side by side in worker processes (one
    torch thread each), and their results are merged in a fixed order, so the report does
    not depend on which job finished first."""
    s = settings.resolved()
    out = Path(s.out)
    if out.exists() and any(out.iterdir()):
        if not s.overwrite:
            raise FileExistsError(f"{out} exists and is not empty; pass --overwrite to replace it")
        for sub in ("runs", "figures", "data"):
            shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    torch.manual_seed(s.seed)
    cfgs = _train_configs(s)
    jobs = _Jobs(s.worker_count())
    results: dict[tuple[int, int], Results] = {}  # (group, seed) -> a job's results
    order: list[str] = []  # the method groups, in report order

    def group(name: str) -> int:
        if name not in order:
            order.append(name)
        return order.index(name)

    try:
        data, t_data = _run_jobs(s, out, cfgs, jobs, results, group, t0)
    except BaseException:
        jobs.close(abort=True)
        raise
    jobs.close()
    res = Results()
    res.stages["study data set"] = t_data
    for key in sorted(results):
        res.merge(results[key])
    seconds = time.perf_counter() - t0
    res.stages["all jobs (wall)"] = seconds
    main_runs = sorted((out / "runs").glob("madg-seed*"))
    _figures(data, out, res, main_runs[:1])
    _write_report(s, out, res, seconds, data)
    log(f"madg run: report written to {out} in {seconds:.0f} s")
    return out


def _run_jobs(
    s: StudySettings, out: Path, cfgs: Mapping[str, Any], jobs: _Jobs,
    results: dict[tuple[int, int], Results], group: Callable[[str], int], t0: float,
) -> tuple[Dataset, float]:
    """Submit every job of the study, run them to the end; returns the study's data set
    and the seconds until it was ready."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/"
                  "{task.total}"), TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("madg run: starting", total=1)
        pending: dict[Any, tuple[str, Any]] = {}

        def submit(kind: str, key: Any, fn: Callable[..., Any], *args: Any) -> None:
            pending[jobs.submit(fn, *args)] = (kind, key)
            bar.update(task, total=len(pending) + int(bar.tasks[0].completed))

        # Jobs needing no study data first, so the workers start while it is generated.
        if s.mairl:
            submit("result", (group("mairl"), 0), _mairl_job, s)
        for name in s.ablations:
            ov = ABLATIONS[name][1]
            if "agents" in ov:
                gs = _generate_settings(s, agents=int(ov["agents"]),
                                        scenario=str(ov.get("scenario", s.scenario)))
                submit("data", name, _generate_job, gs)
            elif int(ov.get("train_episodes", 0)) > s.episodes:
                n_more = int(ov["train_episodes"]) - _train_count(s)
                gs = _generate_settings(s, episodes=n_more, seed=s.seed + 100_003)
                submit("data", name, _generate_job, gs)
        bar.update(task, description="madg run: generating the study's data set")
        data = _study_data(s, out)
        t_data = time.perf_counter() - t0

        def submit_training(method: str, d: Dataset, cfg: Any, full: bool) -> None:
            g = group(method)
            for i in range(s.seeds):
                submit("result", (g, i), _madg_job, d, s, out, cfg, method, i, full)

        submit_training("madg", data, cfgs["main"], True)
        for name in s.baselines:
            if name == "prototype":
                submit_training("prototype", data, cfgs["prototype"], False)
            elif name == "behaviour_cloning":
                g = group(name)
                for i in range(s.seeds):
                    submit("result", (g, i), _baseline_job, name, data, s, i)
            else:
                submit("result", (group(name), 0), _baseline_job, name, data, s, 0)
        for name in s.ablations:
            cfg, n_train = _ablation_config(cfgs["ablation"], ABLATIONS[name][1])
            group(f"ablation:{name}")
            if "agents" in ABLATIONS[name][1] or (n_train or 0) > s.episodes:
                continue  # submitted when its own data set is ready
            abl = _limit_training(data, n_train, s.seed) if n_train else data
            submit_training(f"ablation:{name}", abl, cfg, False)
        while pending:
            bar.update(task, description=f"madg run: {len(pending)} jobs left "
                       f"({jobs.workers} worker{'s' if jobs.workers > 1 else ''})")
            for fut in jobs.wait_first(list(pending)):
                kind, key = pending.pop(fut)
                value = fut.result()
                bar.advance(task)
                if kind == "result":
                    results[key] = value
                    continue
                # An extra data set is ready: train its ablation on it.
                name = str(key)
                cfg, n_train = _ablation_config(cfgs["ablation"], ABLATIONS[name][1])
                d = value if "agents" in ABLATIONS[name][1] else _with_training(data, value)
                submit_training(f"ablation:{name}", d, cfg, False)
    return data, t_data


class _Jobs:
    """Run jobs in a pool of worker processes, or in this process with one worker."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.pool: Any = None
        if workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(
                "spawn"), initializer=_worker_init)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        from concurrent.futures import Future

        if self.pool is not None:
            return self.pool.submit(fn, *args)
        fut: Future[Any] = Future()
        fut.set_result(fn(*args))  # errors propagate at once, in this process
        return fut

    def wait_first(self, futures: list[Any]) -> list[Any]:
        from concurrent.futures import FIRST_COMPLETED, wait

        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        return sorted(done, key=futures.index)

    def close(self, abort: bool = False) -> None:
        """Wait for the workers to finish; with ``abort`` (an error, Ctrl-C) cancel the
        queued jobs and stop the running ones instead of leaving orphans behind."""
        if self.pool is None:
            return
        if not abort:
            self.pool.shutdown()
            return
        procs = list(getattr(self.pool, "_processes", {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(timeout=5)


def _worker_init() -> None:
    torch.set_num_threads(1)


def _generate_settings(s: StudySettings, **overrides: Any) -> Any:
    from madg.data.generate import GenerateSettings

    kw: dict[str, Any] = {"scenario": s.scenario, "episodes": s.episodes, "seed": s.seed,
                          "agents": s.agents}
    kw.update(overrides)
    return GenerateSettings(**kw)


def _generate_job(gs: Any) -> Dataset:
    from madg.data.generate import generate

    return generate(gs)


def _train_count(s: StudySettings) -> int:
    """Training episodes of the study's data set (its 80 % split)."""
    from madg.data.generate import split_assignment

    return int((split_assignment(s.seed, s.episodes, (0.8, 0.1, 0.1)) == TRAIN).sum())


def _with_training(data: Dataset, extra: Dataset) -> Dataset:
    """The study's data set with ``extra``'s episodes added to its training split."""
    if extra.num_agents != data.num_agents or extra.horizon != data.horizon:
        raise DataError("extra training episodes do not match the study's data set")
    ctrl = None
    if data.controls is not None and extra.controls is not None:
        ctrl = torch.cat([data.controls, extra.controls])
    return replace(
        data,
        states=torch.cat([data.states, extra.states]),
        controls=ctrl,
        params={k: torch.cat([v, extra.params[k]]) for k, v in data.params.items()},
        split=torch.cat([data.split, torch.full_like(extra.split, TRAIN)]),
        agent_ids=None if data.agent_ids is None or extra.agent_ids is None
        else torch.cat([data.agent_ids, extra.agent_ids]),
        episode_index=None,
    )


def _madg_job(data: Dataset, s: StudySettings, out: Path, cfg: Any, method: str, i: int,
              full: bool) -> Results:
    res = Results()
    _madg_seed(data, s, out, res, cfg, method, i, full)
    return res


def _baseline_job(name: str, data: Dataset, s: StudySettings, i: int) -> Results:
    res = Results()
    _baseline(name, data, s, res, i)
    return res


def _mairl_job(s: StudySettings) -> Results:
    res = Results()
    t = time.perf_counter()
    _mairl_recovery(s, res)
    res.stages["MA-IRL weight recovery"] = time.perf_counter() - t
    return res


def _train_configs(s: StudySettings) -> dict[str, Any]:
    from madg.learn.presets import preset

    base = preset(s.preset)
    main = replace(base, epochs=min(base.epochs, s.epochs), device=s.device,
                   val_observed=s.observed, patience=min(base.patience, s.patience)
                   if base.patience else 0)
    abl = replace(main, epochs=min(base.epochs, s.ablation_epochs))
    # The prototype's batches of 60 transitions make its epochs ~10x slower than the
    # model's; the study gives it 10 (its preset trains 100).
    proto = replace(preset("prototype"), epochs=min(s.epochs, 10), device=s.device,
                    val_observed=s.observed)
    if s.quick:
        proto = replace(proto, epochs=1)
    return {"main": main, "ablation": abl, "prototype": proto}


def _ablation_config(cfg: Any, overrides: Mapping[str, Any]) -> tuple[Any, int | None]:
    from madg.learn.config import merge

    n_train = overrides.get("train_episodes")
    # Data-set overrides (training episodes, agents) are the study's business.
    rest = {k: v for k, v in overrides.items()
            if k not in ("train_episodes", "agents", "scenario")}
    nested: dict[str, Any] = {}
    for k, v in rest.items():
        head, _, tail = k.partition(".")
        nested.setdefault(head, {})[tail] = v
    return (merge(cfg, nested) if nested else cfg), n_train


def _limit_training(data: Dataset, n: int, seed: int) -> Dataset:
    """Keep only ``n`` training episodes (seeded choice); val and test are unchanged."""
    train = torch.nonzero(data.split == TRAIN).flatten()
    g = torch.Generator().manual_seed(seed + 7919)
    keep = train[torch.randperm(train.numel(), generator=g)[: min(n, train.numel())]]
    others = torch.nonzero(data.split != TRAIN).flatten()
    return data.subset(torch.sort(torch.cat([keep, others])).values)


def _study_data(s: StudySettings, out: Path) -> Dataset:
    from madg.data import io
    from madg.data.generate import GenerateSettings, generate

    gs = GenerateSettings(scenario=s.scenario, episodes=s.episodes, seed=s.seed,
                          agents=s.agents)
    data = generate(gs)
    if int((data.split == TEST).sum()) == 0:
        raise DataError("the study's data set has an empty test split; use more episodes")
    (out / "data").mkdir(exist_ok=True)
    io.save(data, out / "data" / f"{s.scenario}.h5", overwrite=True)
    return data


def _madg_seed(
    data: Dataset, s: StudySettings, out: Path, res: Results, cfg: Any, method: str, i: int,
    full: bool,
) -> Path:
    """Train with seed ``s.seed + i``, adapt the held-out agents, evaluate; returns the run
    directory. ``full`` adds the probe, the in-sample setting and (seed 0) the
    adaptation curve."""
    from madg.evaluate import metrics as M
    from madg.evaluate.protocol import (
        EvaluationSettings,
        evaluate_predictions,
        learned_cost_predictions,
        select_split,
    )
    from madg.learn.adapt import adapt
    from madg.learn.train import train

    test_idx = select_split(data, "test")
    test = data.subset(test_idx)
    ev_settings = EvaluationSettings(observed=s.observed)
    seed = s.seed + i
    run_dir = out / "runs" / f"{method.replace(':', '-')}-seed{seed}"
    t = time.perf_counter()
    tr = train(data, replace(cfg, seed=seed), run_dir)
    res.add(method, "train_seconds", time.perf_counter() - t)
    res.add(method, "epochs", tr.epochs)
    t = time.perf_counter()
    ad = adapt(tr.model, test, observed=s.observed, steps=s.adapt_steps, loss=cfg.loss,
               seed=seed)
    k = s.observed
    ev = evaluate_predictions(ad.predicted[:, k + 1 :].to(test.states), test, k, ev_settings,
                              method, time.perf_counter() - t)
    _record_eval(res, method, ev)
    ev0 = evaluate_predictions(ad.predicted_initial[:, k + 1 :].to(test.states), test, k,
                               ev_settings, f"{method} (mean embedding)")
    res.add(method, "ade_mean_embedding", ev0.ade)
    if ev0.ade > 0:
        res.add(method, "adaptation_gain", 1.0 - ev.ade / ev0.ade)
    if not full:
        return run_dir
    _record_eval(res, f"{method} (mean embedding)", ev0)
    # Embedding probe: fit on the training agents' learned embeddings, score on the
    # held-out agents' fitted ones.
    learned = _training_embeddings(tr.model, data)
    if learned is not None:
        emb_tr, idx_tr = learned
        for name in ("goal", "weights"):
            if name in data.params:
                try:
                    probe = M.linear_probe(emb_tr, data.params[name][idx_tr].to(emb_tr),
                                           ad.embeddings.detach().to(emb_tr),
                                           test.params[name].to(emb_tr), ridge=1e-3)
                    res.add(method, f"probe_r2_{name}", float(probe.mean_r2))
                except MadgError as e:
                    res.notes.append(f"probe {name} skipped: {e}")
    res.add(method, "one_step_velocity_error",
            _one_step_model_error(tr.model, test, ad.embeddings, k))
    # The learned cost in madg's solver (held-out agents, fitted embeddings).
    t = time.perf_counter()
    try:
        pred = learned_cost_predictions(tr.model, test, ad.embeddings.detach(), k)
        ev_s = evaluate_predictions(pred, test, k, ev_settings, f"{method} (learned cost in "
                                    "solver)", time.perf_counter() - t)
        _record_eval(res, f"{method} (learned cost in solver)", ev_s)
    except MadgError as e:
        res.notes.append(f"learned cost in the solver skipped: {e}")
    # In-sample: training episodes with their learned embeddings.
    _in_sample(tr.model, data, s, res, method)
    # Adaptation curve: error against k (first seed only; it is a curve per k).
    if i == 0:
        curve = []
        for kk in s.adaptation_ks:
            if not 1 <= kk < data.horizon:
                continue
            a2 = adapt(tr.model, test, observed=kk, steps=s.adapt_steps, loss=cfg.loss,
                       seed=seed)
            e2 = evaluate_predictions(a2.predicted[:, kk + 1 :].to(test.states), test, kk,
                                      EvaluationSettings(observed=kk))
            e0 = evaluate_predictions(a2.predicted_initial[:, kk + 1 :].to(test.states),
                                      test, kk, EvaluationSettings(observed=kk))
            curve.append((kk, e2.ade, e0.ade))
        res.curves.setdefault(method, {})["adaptation_k"] = [[float(c) for c in row]
                                                             for row in curve]
    return run_dir


def _one_step_model_error(model: Any, data: Dataset, embeddings: torch.Tensor, k: int
                          ) -> float:
    """Mean planar-velocity error (m/s) of one-step predictions x_{t+1} from the true x_t,
    t = k..T-1 (held-out agents with their fitted embeddings), in one batched call."""
    from madg.evaluate import metrics as M
    from madg.evaluate.protocol import planar_velocity

    p = next(model.parameters())
    E, T = data.num_episodes, data.horizon
    x = data.states[:, k:T]  # (E, T-k, N, n)
    flat = x.reshape(E * (T - k), *x.shape[2:]).to(p)
    emb = embeddings.detach().to(p).repeat_interleave(T - k, dim=0)
    with torch.no_grad():
        nxt, _ = model.rollout(flat, emb, 1)
    pred = nxt[:, -1].reshape(x.shape).to(data.states)
    return float(M.position_errors(planar_velocity(data, pred),
                                   planar_velocity(data, data.states[:, k + 1 :])).mean())


def _training_embeddings(model: Any, data: Dataset) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The learned embeddings (E_train, N, d) of the training episodes, if per episode."""
    table = getattr(model, "embeddings", None)
    if table is None:
        return None
    weight = table.weight if hasattr(table, "weight") else table
    idx = torch.nonzero(data.split == TRAIN).flatten()
    E, N = idx.numel(), data.num_agents
    if weight.shape[0] != E * N:
        return None  # identity or index embeddings: no per-episode ground truth
    return weight.detach().reshape(E, N, -1).double(), idx


def _in_sample(model: Any, data: Dataset, s: StudySettings, res: Results, method: str) -> None:
    """Training episodes rolled out from step k with their learned embeddings."""
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictions
    from madg.learn.adapt import predict

    learned = _training_embeddings(model, data)
    if learned is None:
        return
    emb, idx = learned
    train = data.subset(idx)
    p = next(model.parameters())
    with torch.no_grad():
        pred = predict(model, train.states.to(p), emb.to(p), s.observed)
    ev = evaluate_predictions(pred[:, s.observed + 1 :].to(train.states), train, s.observed,
                              EvaluationSettings(observed=s.observed, split="train"))
    res.add(method, "ade_in_sample", ev.ade)
    res.add(method, "fde_in_sample", ev.fde)


def _baseline(name: str, data: Dataset, s: StudySettings, res: Results, i: int) -> None:
    """Evaluate one baseline (seed ``s.seed + i`` where it trains) on the test split."""
    from madg.evaluate.baselines import (
        BCSettings,
        ConstantVelocity,
        MAIRLPredictor,
        MAIRLSettings,
        Oracle,
        RolloutSettings,
        train_behaviour_cloning,
    )
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

    ev_settings = EvaluationSettings(observed=s.observed)
    if name == "constant_velocity":
        predictor: Any = ConstantVelocity()
    elif name == "behaviour_cloning":
        predictor = train_behaviour_cloning(
            data, BCSettings(seed=s.seed + i, steps=200 if s.quick else 1500))
    elif name == "oracle":
        predictor = Oracle(data)
    elif name == "mairl_goal":
        predictor = MAIRLPredictor(data, settings=MAIRLSettings(
            iterations=3 if s.quick else 12, schedule="simultaneous",
            rollout=RolloutSettings(mode="closed_loop", rollouts=10, control_noise=None)))
    else:
        raise MadgError(f"unknown baseline {name!r}")
    _record_eval(res, name, evaluate_predictor(predictor, data, ev_settings, name))
    if name in ("constant_velocity", "behaviour_cloning"):
        from madg.evaluate.protocol import one_step_errors

        res.add(name, "one_step_velocity_error", float(one_step_errors(
            predictor, data, "test", start=s.observed, quantity="velocity").mean()))


def _mairl_recovery(s: StudySettings, res: Results) -> None:
    """MA-IRL on the prior work's data set: recovered against true weights (cosine)."""
    from madg.data.generate import GenerateSettings, generate
    from madg.evaluate import metrics as M
    from madg.evaluate.baselines import MAIRLSettings, RolloutSettings, mairl
    from madg.evaluate.baselines.mairl import dataset_demonstrations, dataset_game_builder

    # Demonstrations and model rollouts alike sample the closed-loop ECE policy of one
    # 60-step solve with the prior work's N(0, I) control noise (its receding re-plans
    # cost ~40 s an MA-IRL iteration here; benchmarks/bench_mairl.py measures both modes;
    # demonstrations from re-plans with closed-loop model rollouts are a misspecified
    # model, which recovers agent 0's weights at cosine ~0.6 only).
    demos_ds = generate(GenerateSettings(scenario="maxent-madg", episodes=s.mairl_demos,
                                         seed=s.seed, mode="full"))
    demos = dataset_demonstrations(demos_ds)
    N = demos_ds.num_agents
    make_game = dataset_game_builder(demos_ds, horizon=demos_ds.horizon)
    true_w = demos_ds.params["weights"][0]  # (N, 3)
    result = mairl(demos, make_game, torch.ones(1, N, 3, dtype=demos_ds.states.dtype),
                   MAIRLSettings(iterations=s.mairl_iterations, schedule="in_turn",
                                 rollout=RolloutSettings(mode="closed_loop", rollouts=20,
                                                         control_noise=1.0),
                                 seed=s.seed + 1))
    cos = M.cosine_similarity(result.weights[0], true_w.to(result.weights))
    for i in range(N):
        res.add("mairl", f"cosine_agent{i}", float(cos[i]))
        res.values.setdefault("mairl", {})[f"weights_agent{i}"] = [
            float(v) for v in result.weights[0, i]]
    res.add("mairl", "runtime_s", result.runtime_s)


# ---- figures and report ----------------------------------------------------------------
def _figures(data: Dataset, out: Path, res: Results, main_runs: Sequence[Path]) -> None:
    from madg.plotting import data as pdata
    from madg.plotting import learn as plearn
    from madg.plotting import report as preport

    fig = out / "figures"
    pdata.plot_episode(data, 0, fig / "fig2_episode.png")
    pdata.plot_all(data, fig / "fig3_all_episodes.png")
    if main_runs:
        plearn.plot_run(main_runs[0], fig)
    preport.plot_error_by_horizon(res.curves, fig / "error_by_horizon.png")
    preport.plot_adaptation(res.curves, fig / "adaptation_k.png")


def _fmt(s: tuple[float, float, int] | None, digits: int = 3) -> str:
    if s is None:
        return "–"
    m, sd, n = s
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


def targets(res: Results) -> list[tuple[str, str, bool | None]]:
    """The issue's targets: (target, measured, met) for the default study."""
    out: list[tuple[str, str, bool | None]] = []

    def mean(method: str, metric: str) -> float | None:
        s = res.summary(method, metric)
        return None if s is None else s[0]

    ade, cv, bc, orc = (mean("madg", "ade"), mean("constant_velocity", "ade"),
                        mean("behaviour_cloning", "ade"), mean("oracle", "ade"))
    if ade is not None and cv is not None:
        out.append(("madg ADE <= 0.5 x constant velocity", f"{ade:.3f} vs 0.5 x {cv:.3f}",
                    ade <= 0.5 * cv))
    if ade is not None and bc is not None:
        out.append(("madg ADE < behaviour cloning", f"{ade:.3f} vs {bc:.3f}", ade < bc))
    if ade is not None and orc is not None:
        out.append(("madg ADE <= 1.5 x oracle", f"{ade:.3f} vs 1.5 x {orc:.3f}",
                    ade <= 1.5 * orc))
    cr, dcr = mean("madg", "collision_rate"), mean("madg", "data_collision_rate")
    if cr is not None and dcr is not None:
        out.append(("madg collision rate <= data's", f"{cr:.3f} vs {dcr:.3f}", cr <= dcr + 1e-12))
    gain = mean("madg", "adaptation_gain")
    if gain is not None:
        out.append(("online adaptation cuts ADE >= 30 % vs mean embedding",
                    f"{100 * gain:.1f} %", gain >= 0.3))
    for name in ("goal", "weights"):
        r2 = mean("madg", f"probe_r2_{name}")
        if r2 is not None:
            out.append((f"embedding probe R^2 >= 0.8 ({name})", f"{r2:.3f}", r2 >= 0.8))
    cos = [mean("mairl", f"cosine_agent{i}") for i in range(8)]
    cos_v = [c for c in cos if c is not None]
    if cos_v:
        out.append(("MA-IRL cosine similarity >= 0.99 per agent",
                    ", ".join(f"{c:.4f}" for c in cos_v), min(cos_v) >= 0.99))
    return out


def _write_report(s: StudySettings, out: Path, res: Results, seconds: float,
                  data: Dataset) -> None:
    from madg import __version__
    from madg.data.io import write_json, write_text_atomic

    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    write_json(out / "settings.json", {"study": settings, "madg_version": __version__,
                                       "seconds": seconds})
    tg = targets(res)
    write_json(out / "metrics.json", {
        "rows": res.rows(),
        "curves": res.curves,
        "targets": [{"target": t, "measured": m, "met": ok} for t, m, ok in tg],
        "notes": res.notes,
        "seconds": seconds,
        "stage_seconds": res.stages,
    })
    metrics = ["ade", "fde", "collision_rate", "goal_reach_rate", "min_distance_w1",
               "one_step_velocity_error"]
    lines = [
        "# madg study report", "",
        f"Scenario `{s.scenario}`, {data.num_episodes} episodes ({data.num_agents} agents, "
        f"{data.horizon} steps of {data.dt} s), k = {s.observed} observed steps, "
        f"{s.seeds} seed(s) per trained method; madg {__version__}; {seconds:.0f} s.",
        "" if not s.quick else "**Quick mode: budgets are tiny; the numbers mean nothing.**",
        "",
        "## Held-out agents (test split)", "",
        "| method | " + " | ".join(metrics) + " |",
        "|---" * (len(metrics) + 1) + "|",
    ]
    for method in res.values:
        if method.startswith("ablation:") or method == "mairl":
            continue
        if not any(m in res.values[method] for m in metrics):
            continue
        lines.append(f"| {method} | " + " | ".join(_fmt(res.summary(method, m))
                                                  for m in metrics) + " |")
    dcr = res.summary("constant_velocity", "data_collision_rate")
    lines += ["", f"Data collision rate on these steps: {_fmt(dcr)}.", ""]
    lines += ["## madg's model: more numbers", "",
              "| metric | value |", "|---|---|"]
    for m in ("ade_mean_embedding", "adaptation_gain", "probe_r2_goal", "probe_r2_weights",
              "ade_in_sample", "fde_in_sample", "train_seconds", "epochs"):
        lines.append(f"| {m} | {_fmt(res.summary('madg', m))} |")
    lines += ["", "## Ablations (test split, held-out agents)", "",
              "| variant | ADE | FDE | collision rate | adaptation gain |", "|---|---|---|---|---|",
              f"| madg (all terms) | {_fmt(res.summary('madg', 'ade'))} | "
              f"{_fmt(res.summary('madg', 'fde'))} | "
              f"{_fmt(res.summary('madg', 'collision_rate'))} | "
              f"{_fmt(res.summary('madg', 'adaptation_gain'))} |"]
    for name in s.ablations:
        m = f"ablation:{name}"
        lines.append(f"| {name}: {ABLATIONS[name][0]} | {_fmt(res.summary(m, 'ade'))} | "
                     f"{_fmt(res.summary(m, 'fde'))} | {_fmt(res.summary(m, 'collision_rate'))}"
                     f" | {_fmt(res.summary(m, 'adaptation_gain'))} |")
    lines.append("")
    lines.append(f"Ablations train for at most {s.ablation_epochs} epochs (the main model "
                 f"{s.epochs}), so compare them with each other.")
    if "mairl" in res.values:
        lines += ["", "## MA-IRL on the prior work's maxent-madg demonstrations", "",
                  f"{s.mairl_demos} demonstrations, {s.mairl_iterations} iterations.", "",
                  "| agent | recovered weights | cosine similarity |", "|---|---|---|"]
        i = 0
        while f"cosine_agent{i}" in res.values["mairl"]:
            w = res.values["mairl"].get(f"weights_agent{i}", [])
            lines.append(f"| {i} | {', '.join(f'{v:.3f}' for v in w)} | "
                         f"{_fmt(res.summary('mairl', f'cosine_agent{i}'), 4)} |")
            i += 1
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for t, m, ok in tg:
        lines.append(f"| {t} | {m} | {'yes' if ok else 'no'} |")
    if res.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in res.notes]
    if res.stages:
        lines += ["", "## Time per stage", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in res.stages.items()]
    lines += ["", "## Figures", ""]
    for p in sorted((out / "figures").glob("*.png")):
        lines.append(f"![{p.stem}](figures/{p.name})")
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
