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
}

DEFAULT_ABLATIONS = (
    "no_ece",
    "no_entropy",
    "no_acceleration",
    "no_embedding_loss",
    "exact_logdet",
    "known_dynamics",
)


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
    mairl_iterations: int = 20
    """MA-IRL iterations (both agents updated from one set of rollouts per iteration)."""
    quick: bool = False
    """A reduced study for smoke tests (tiny data, networks and budgets)."""
    overwrite: bool = False
    """Replace an existing report directory's contents."""
    device: str = "cpu"
    """Torch device of training."""

    def __post_init__(self) -> None:
        if self.seeds < 1 or self.episodes < 10:
            raise MadgError("a study needs seeds >= 1 and episodes >= 10")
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
        )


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
    """Run the whole study and write the report; returns the report directory."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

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
    res = Results()
    train_cfgs = _train_configs(s)
    steps_total = 4 + len(s.ablations)
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/"
                  "{task.total}"), TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("madg run", total=steps_total)

        def step(msg: str) -> None:
            bar.update(task, description=f"madg run: {msg}")

        step("generating data")
        data = _study_data(s, out)
        bar.advance(task)

        step("training madg's model")
        main_runs = _madg_method(data, s, out, res, train_cfgs["main"], "madg", bar, full=True)
        bar.advance(task)

        step("baselines")
        _baselines(data, s, out, res, train_cfgs)
        bar.advance(task)

        step("MA-IRL on maxent-madg demonstrations")
        if s.mairl:
            _mairl_recovery(s, out, res, log)
        bar.advance(task)

        for name in s.ablations:
            step(f"ablation {name}")
            cfg, n_train = _ablation_config(train_cfgs["ablation"], ABLATIONS[name][1])
            abl_data = _limit_training(data, n_train, s.seed) if n_train else data
            _madg_method(abl_data, s, out, res, cfg, f"ablation:{name}", bar, full=False)
            bar.advance(task)

    seconds = time.perf_counter() - t0
    _figures(data, out, res, main_runs)
    _write_report(s, out, res, seconds, data)
    log(f"madg run: report written to {out} in {seconds:.0f} s")
    return out


def _train_configs(s: StudySettings) -> dict[str, Any]:
    from madg.learn.presets import preset

    base = preset(s.preset)
    main = replace(base, epochs=min(base.epochs, s.epochs), device=s.device,
                   val_observed=s.observed)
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
    rest = {k: v for k, v in overrides.items() if k != "train_episodes"}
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


def _madg_method(
    data: Dataset, s: StudySettings, out: Path, res: Results, cfg: Any, method: str,
    bar: Any, full: bool,
) -> list[Path]:
    """Train over seeds, adapt held-out agents, evaluate; returns the run directories."""
    from madg.evaluate import metrics as M
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictions, select_split
    from madg.learn.adapt import adapt
    from madg.learn.train import train

    runs = []
    test_idx = select_split(data, "test")
    test = data.subset(test_idx)
    ev_settings = EvaluationSettings(observed=s.observed)
    for i in range(s.seeds):
        seed = s.seed + i
        run_dir = out / "runs" / f"{method.replace(':', '-')}-seed{seed}"
        t = time.perf_counter()
        tr = train(data, replace(cfg, seed=seed), run_dir)
        res.add(method, "train_seconds", time.perf_counter() - t)
        res.add(method, "epochs", tr.epochs)
        runs.append(run_dir)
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
            continue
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
    del test_idx
    return runs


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


def _baselines(data: Dataset, s: StudySettings, out: Path, res: Results,
               cfgs: Mapping[str, Any]) -> None:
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
    for name in s.baselines:
        if name == "constant_velocity":
            _record_eval(res, "constant_velocity",
                         evaluate_predictor(ConstantVelocity(), data, ev_settings,
                                            "constant_velocity"))
        elif name == "behaviour_cloning":
            for i in range(s.seeds):
                bc = train_behaviour_cloning(
                    data, BCSettings(seed=s.seed + i, steps=200 if s.quick else 1500))
                _record_eval(res, "behaviour_cloning",
                             evaluate_predictor(bc, data, ev_settings, "behaviour_cloning"))
        elif name == "oracle":
            _record_eval(res, "oracle", evaluate_predictor(Oracle(data), data, ev_settings,
                                                           "oracle"))
        elif name == "prototype":
            _madg_method(data, s, out, res, cfgs["prototype"], "prototype", None, full=False)
        elif name == "mairl_goal":
            pred = MAIRLPredictor(data, settings=MAIRLSettings(
                iterations=3 if s.quick else 12, schedule="simultaneous",
                rollout=RolloutSettings(mode="closed_loop", rollouts=10, control_noise=None)))
            _record_eval(res, "mairl_goal", evaluate_predictor(pred, data, ev_settings,
                                                               "mairl_goal"))


def _mairl_recovery(s: StudySettings, out: Path, res: Results, log: Callable[[str], None]
                    ) -> None:
    """MA-IRL on the prior work's data set: recovered against true weights (cosine)."""
    from madg.data.generate import GenerateSettings, generate
    from madg.evaluate import metrics as M
    from madg.evaluate.baselines import MAIRLSettings, RolloutSettings, mairl
    from madg.evaluate.baselines.mairl import dataset_demonstrations, dataset_game_builder

    demos_ds = generate(GenerateSettings(scenario="maxent-madg", episodes=s.mairl_demos,
                                         seed=s.seed))
    demos = dataset_demonstrations(demos_ds)
    N = demos_ds.num_agents
    # Model rollouts: one closed-loop solve of the 60-step game per iteration with the
    # prior work's N(0, I) control noise (the receding re-plans of its data generation
    # cost ~40 s an iteration here; benchmarks/bench_mairl.py measures both).
    make_game = dataset_game_builder(demos_ds, horizon=demos_ds.horizon)
    true_w = demos_ds.params["weights"][0]  # (N, 3)
    result = mairl(demos, make_game, torch.ones(1, N, 3, dtype=demos_ds.states.dtype),
                   MAIRLSettings(iterations=s.mairl_iterations, schedule="simultaneous",
                                 rollout=RolloutSettings(mode="closed_loop", rollouts=20),
                                 seed=s.seed))
    cos = M.cosine_similarity(result.weights[0], true_w.to(result.weights))
    for i in range(N):
        res.add("mairl", f"cosine_agent{i}", float(cos[i]))
        res.values.setdefault("mairl", {})[f"weights_agent{i}"] = [
            float(v) for v in result.weights[0, i]]
    res.add("mairl", "runtime_s", result.runtime_s)
    log(f"MA-IRL: recovered {result.weights[0].tolist()} (true {true_w.tolist()}), "
        f"cosine {cos.tolist()}")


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
    })
    metrics = ["ade", "fde", "collision_rate", "goal_reach_rate", "min_distance_w1"]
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
    lines += ["", "## Figures", ""]
    for p in sorted((out / "figures").glob("*.png")):
        lines.append(f"![{p.stem}](figures/{p.name})")
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
