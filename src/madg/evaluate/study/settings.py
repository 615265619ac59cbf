"""The study's settings (``madg run``), its ablation variants and the training
configurations derived from them."""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from madg.errors import InvalidValueError

#: Ablation variants of the default study: name -> (description, TrainConfig overrides).
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "no_ece": ("ECE loss off", {"loss.ece": 0.0}),
    "no_entropy": ("entropy (log-det) term off", {"loss.entropy": 0.0}),
    "no_acceleration": ("acceleration loss off", {"loss.acceleration": 0.0}),
    "no_embedding_loss": ("embedding loss off", {"loss.embedding": 0.0}),
    "no_dynamics": ("dynamics loss off", {"loss.dynamics": 0.0}),
    # The control of the matched budget: every term on, trained like every variant.
    "all_terms": ("every term on (the control, same budget)", {}),
    "no_cost": ("no cost learning: ECE and entropy terms off", {"loss.ece": 0.0,
                                                                "loss.entropy": 0.0}),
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

ALL_ABLATIONS = tuple(ABLATIONS)
#: The default study's ablations (``--full``: all of them), each at the same budget.
DEFAULT_ABLATIONS = ("all_terms", "no_cost", "no_ece", "episodes_100")

#: The prediction baselines of :mod:`madg.evaluate.baselines.fitting` (same names).
PREDICTION_BASELINES = ("cv_least_squares", "ca_least_squares", "recurrent_bc",
                        "recurrent_bc_tf", "forecaster", "forecaster_k5")
#: Methods a study (and ``madg evaluate --methods``) can evaluate beside madg's model:
#: ``prototype`` is the paper's preset (trained), ``inverse_game`` the known-features
#: inverse game (the ceiling), ``learned_game`` the learned game cost of issue 12,
#: ``learned_game_goals`` its goal-conditioned track (the goals given to the cost, as a
#: robot's announced destination; compare it with the oracle).
BASELINES = ("constant_velocity", "behaviour_cloning", "oracle", "prototype", "mairl_goal",
             *PREDICTION_BASELINES, "inverse_game", "learned_game", "learned_game_goals")
DEFAULT_BASELINES = ("constant_velocity", "cv_least_squares", "ca_least_squares",
                     "behaviour_cloning", "recurrent_bc", "forecaster", "oracle",
                     "inverse_game", "learned_game")
#: Methods fitted for one k (the encoders of the learned baselines take the k-step prefix,
#: the least-squares windows are chosen on validation at k): the curve against k fits
#: them once per k. Every other method predicts after any k from one fit.
K_FITTED = PREDICTION_BASELINES
#: Names of ``madg run --methods``: madg's policy model (``madg``, its rows with the mean
#: embedding included; ``madg_mean_embedding`` names the same job) and every baseline.
RUN_METHODS = ("madg", "madg_mean_embedding", *BASELINES)
#: The k of the full study's curve against k.
FULL_CURVE_KS = (5, 10, 20, 30)
#: Methods trained at every seed (the others are deterministic: one run).
SEEDED_BASELINES = ("behaviour_cloning", "prototype", "recurrent_bc", "recurrent_bc_tf",
                    "forecaster", "forecaster_k5", "learned_game", "learned_game_goals")


@dataclass(frozen=True)
class StudySettings:
    """Settings of ``madg run`` (a config file given with ``--config`` overrides these)."""

    out: Path = Path("report")
    """Report directory (the data set and runs go below it)."""
    seed: int = 0
    """Seed of the data set; model seeds are seed, seed+1, ..."""
    seeds: int = 2
    """Seeds per trained method and ablation (mean and standard deviation over them;
    ``full``: at least 5)."""
    scenario: str = "crossing"
    """Scenario of the study's data set."""
    episodes: int = 500
    """Episodes of the study's data set (split 80/10/10 by episode)."""
    agents: int | None = None
    """Agents per episode (None: the scenario's default)."""
    options: str = ""
    """Scenario options of the study's data sets, a JSON object as ``madg generate
    --options`` takes (e.g. wider weight ranges: a track where the private weights change
    the paths); the shifted data sets add their own on top."""
    population: int | None = None
    """Agent identities of the study's data sets (``madg generate --population``: agents
    with fixed weights recur across episodes); None: weights drawn per agent."""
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
    """Ablation variants (names in madg.evaluate.study.ABLATIONS; ``full``: all). Every
    variant trains for ``ablation_epochs`` with the main runs' patience; the data-size
    variants scale epochs, patience and the validation interval by 400 / their training
    episodes, so that every variant takes the same number of gradient steps and is
    validated at the same ones."""
    adapt_steps: int = 150
    """Adam steps fitting a held-out agent's embedding."""
    adaptation_ks: tuple[int, ...] = (2, 5, 10, 20, 30)
    """Observed lengths k of the online-adaptation curve (error against k)."""
    baselines: tuple[str, ...] = DEFAULT_BASELINES
    """Methods evaluated beside madg's model (names in madg.evaluate.study.BASELINES;
    ``full``: all)."""
    methods: tuple[str, ...] = ()
    """The methods to run, as ``madg evaluate --methods``: madg (madg's policy model;
    madg_mean_embedding names the same run) and any of the baselines; empty: madg and
    ``baselines``. Named methods replace ``baselines`` (``full`` included); the
    ablations are ``ablations``' (pass --ablations with no name for none)."""
    data_seeds: int = 1
    """Generator seeds of the study's data set (seed, seed + 1, ...): madg's model and
    every method are fitted and evaluated on each; the report gives each data set's
    table and the pooled one (intervals over the test episodes of all). ``full``: at
    least 2. (The ablations, MA-IRL and the curves run on the first data set.)"""
    curve_ks: tuple[int, ...] = ()
    """The k of the curve against k for every method (seed 0, first data set; a method
    fitted for one k is fitted once per k); empty: no curve; ``full``: 5, 10, 20, 30."""
    inverse_starts: int = 1
    """Starts per episode of the inverse game's fit (``madg infer``'s 1: the empirical
    prior's mean; ``full``: 4, the mean and sigma points)."""
    inverse_steps: int = 32
    """BFGS iterations per start of the inverse game's fit (``madg infer``'s 32;
    ``full``: 40; crossing val split, k = 10: 1 x 32 ADE 0.291, 4 x 20 0.310)."""
    game_epochs: int = 30
    """Training epochs of the learned game cost (GameTrainSettings.epochs)."""
    game_restarts: int = 2
    """Initialisations of each learned-game training, the lowest training NLL kept
    (GameTrainSettings.restarts and restart_choice; the 5-seed test ADE on the crossing
    was 0.331 +- 0.026 with 2 against 0.352 +- 0.057 with 1, BENCHMARKS.md). 2 since the
    nineteenth session: with one, the study's learned-game figure is one draw of a
    training with bad optima (seed 1 ended at NLL 0.818 and test ADE ~0.48 once the LQ
    solve's rounding changed), and by NLL the second restart costs its cost training
    only (~60 s a job), not a second encoder."""
    game_restart_epochs: int | None = 12
    """Epochs each restart trains before the choice by NLL; the kept one trains on to
    ``game_epochs`` (GameTrainSettings.restart_epochs; None: all to the end). On the
    study's crossing data the choice at 12 of 30 was the final one for 6 model seeds of 6
    (benchmarks/restart_choice.py), and it saves ~40 s of each learned-game job."""
    full: bool = False
    """The whole study: at least 5 seeds, every ablation and method, the inverse game at
    full settings, the curve against k (5, 10, 20, 30) for every method."""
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
    resume: bool = False
    """Run only the jobs an earlier, interrupted run of the same settings into ``out`` did
    not finish: each job's results are kept in OUT/jobs/ as it ends, and are reused
    where the settings and madg's source are the same (others are run again)."""
    report_only: bool = False
    """Write the report from the jobs an earlier run of the same settings and source
    finished in ``out`` (as ``resume`` reuses them), running none of the others: a
    report of an interrupted study, its missing jobs listed in its notes."""
    device: str = "cpu"
    """Torch device of training."""
    workers: int = 0
    """Worker processes of the embedded Dask cluster running the study's independent
    jobs (trainings, data sets, baselines) side by side, one torch thread each; 0: one
    per CPU core (quick studies: 1), 1: all jobs in this process, no cluster."""
    scheduler: str | None = None
    """Address of an existing Dask scheduler (e.g. tcp://10.0.0.5:8786) to send the
    jobs to instead of the embedded cluster; its workers need madg installed and must
    see the report directory (a shared file system)."""

    def __post_init__(self) -> None:
        _check_types(self)
        if self.seeds < 1:
            raise InvalidValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.episodes < 10:
            raise InvalidValueError(f"episodes must be >= 10, got {self.episodes}")
        if self.observed < 1 or self.epochs < 0 or self.ablation_epochs < 0:
            raise InvalidValueError("observed must be >= 1, epochs and ablation_epochs >= 0")
        if self.adapt_steps < 0 or self.inverse_starts < 1 or self.inverse_steps < 0 \
                or self.game_epochs < 0 or self.game_restarts < 1 \
                or (self.game_restart_epochs is not None and self.game_restart_epochs < 1):
            raise InvalidValueError("adapt_steps, inverse_steps and game_epochs must be >= 0, "
                                    "inverse_starts, game_restarts and game_restart_epochs "
                                    ">= 1")
        if self.device != "cpu" and not self.device.startswith(("cuda", "mps")):
            raise InvalidValueError(f"unknown device {self.device!r}; choose cpu, cuda[:i] or mps")
        if self.workers < 0:
            raise InvalidValueError(f"workers must be >= 0, got {self.workers}")
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown:
            raise InvalidValueError(f"unknown ablations {unknown}; choose from {sorted(ABLATIONS)}")
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise InvalidValueError(f"unknown baselines {bad}; choose from {list(BASELINES)}")
        bad = [m for m in self.methods if m not in RUN_METHODS]
        if bad:
            raise InvalidValueError(f"unknown methods {bad}; choose from "
                                    f"{', '.join(RUN_METHODS)}")
        if self.data_seeds < 1:
            raise InvalidValueError(f"data_seeds must be >= 1, got {self.data_seeds}")
        for name in ("curve_ks", "adaptation_ks"):
            if any(k < 1 for k in getattr(self, name)):
                raise InvalidValueError(f"{name} must be >= 1, got {list(getattr(self, name))}")
        if self.mairl_demos < 1 or self.mairl_iterations < 0:
            raise InvalidValueError(f"mairl_demos must be >= 1 and mairl_iterations >= 0, got "
                                    f"{self.mairl_demos}, {self.mairl_iterations}")
        from madg.data.generate import parse_options

        parse_options(self.options)  # a one-line error now, not at the data set's job
        if self.population is not None and self.population < 1:
            raise InvalidValueError(f"population must be >= 1, got {self.population}")

    @property
    def trains_madg(self) -> bool:
        """Whether madg's policy model is one of the methods run."""
        return not self.methods or bool({"madg", "madg_mean_embedding"} & set(self.methods))

    def resolved(self) -> StudySettings:
        """The settings actually run (``quick`` shrinks every budget)."""
        s = self
        if s.full:
            s = replace(s, seeds=max(s.seeds, 5), ablations=ALL_ABLATIONS,
                        baselines=BASELINES, inverse_starts=max(s.inverse_starts, 4),
                        inverse_steps=max(s.inverse_steps, 40),
                        data_seeds=max(s.data_seeds, 2), curve_ks=s.curve_ks or FULL_CURVE_KS,
                        game_restarts=max(s.game_restarts, 2))
        if s.report_only:
            s = replace(s, resume=True)
        if s.methods:
            s = replace(s, baselines=tuple(m for m in dict.fromkeys(s.methods)
                                           if m in BASELINES))
        if not s.quick:
            return s
        # quick shrinks the full study too (a smoke run of --full)
        return replace(
            s,
            seeds=1,
            episodes=min(s.episodes, 40),
            epochs=min(s.epochs, 2),
            ablation_epochs=min(s.ablation_epochs, 1),
            ablations=s.ablations[:1],
            adapt_steps=min(s.adapt_steps, 10),
            adaptation_ks=tuple(k for k in s.adaptation_ks if k <= 10)[:2] or (5,),
            curve_ks=s.curve_ks[:2],
            mairl_demos=min(s.mairl_demos, 6),
            mairl_iterations=min(s.mairl_iterations, 3),
            inverse_starts=1,
            inverse_steps=min(s.inverse_steps, 2),
            game_epochs=min(s.game_epochs, 1),
            game_restarts=1,
            preset="quick" if s.preset == "default" else s.preset,
            workers=s.workers or 1,
        )

    def worker_count(self) -> int:
        """Worker processes of the embedded cluster (1: the jobs run in this process)."""
        return self.workers or max(1, os.cpu_count() or 1)


def _check_types(s: StudySettings) -> None:
    """One-line errors for values of the wrong type (a config file's {"episodes": "many"})."""
    for f in fields(s):
        v = getattr(s, f.name)
        t = str(f.type)
        if t.startswith("tuple"):
            ok = isinstance(v, tuple) and all(isinstance(x, int if "int" in t else str)
                                              and not isinstance(x, bool) for x in v)
        elif t in ("int", "float"):
            ok = isinstance(v, (int, float) if t == "float" else int) and not isinstance(v, bool)
        elif t == "bool":
            ok = isinstance(v, bool)
        elif t == "str":
            ok = isinstance(v, str)
        elif t == "Path":
            ok = isinstance(v, Path)
        elif t.startswith("int | None"):
            ok = v is None or (isinstance(v, int) and not isinstance(v, bool))
        elif t.startswith("str | None"):
            ok = v is None or isinstance(v, str)
        else:
            ok = True
        if not ok:
            raise InvalidValueError(f"setting {f.name} must be of type {t}, got {v!r}")


def load_study_config(path: Path) -> dict[str, Any]:
    """Overrides of :class:`StudySettings` from a JSON or TOML file."""
    if not path.is_file():
        raise InvalidValueError(f"config file {path} does not exist")
    text = path.read_text()
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise InvalidValueError(f"cannot parse config file {path}: {e}") from None
    if not isinstance(data, dict):
        raise InvalidValueError(f"config file {path} must hold a table/object of settings")
    names = {f.name for f in fields(StudySettings)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InvalidValueError(f"config file {path}: unknown settings {unknown}")
    out = dict(data)
    for k in ("ablations", "adaptation_ks", "baselines", "methods", "curve_ks"):
        if k in out and isinstance(out[k], list):
            out[k] = tuple(out[k])
    if "out" in out:
        out["out"] = Path(out["out"]) if isinstance(out["out"], str) else out["out"]
    try:  # a value of the wrong type: one line now, not a traceback later
        StudySettings(**out)
    except TypeError as e:
        raise InvalidValueError(f"config file {path}: {e}") from None
    except InvalidValueError as e:
        raise InvalidValueError(f"config file {path}: {e}") from None
    return out


# ---- what the settings imply -------------------------------------------------------------
def generate_settings(s: StudySettings, **overrides: Any) -> Any:
    """The generation settings of the study's data set, with ``overrides``."""
    from madg.data.generate import GenerateSettings

    kw: dict[str, Any] = {"scenario": s.scenario, "episodes": s.episodes, "seed": s.seed,
                          "agents": s.agents, "population": s.population}
    # A data set's own options (a shift's) on top of the study's; a data set of another
    # scenario (the circle's shift and ablations) takes those of the study's it has.
    from madg.data.generate import parse_options
    from madg.data.scenarios import SCENARIOS

    study = parse_options(s.options)
    scenario = overrides.get("scenario", s.scenario)
    if scenario != s.scenario and study:
        has = {f.name for f in fields(SCENARIOS[scenario].config_type)}
        study = {k: v for k, v in study.items() if k in has}
    options = {**study, **parse_options(overrides.pop("options", ""))}
    kw.update(overrides)
    if options:
        kw["options"] = json.dumps(options, sort_keys=True)
    return GenerateSettings(**kw)


def train_count(s: StudySettings) -> int:
    """Training episodes of the study's data set (its 80 % split)."""
    from madg.data.dataset import TRAIN
    from madg.data.generate import split_assignment

    return int((split_assignment(s.seed, s.episodes, (0.8, 0.1, 0.1)) == TRAIN).sum())


def train_configs(s: StudySettings) -> dict[str, Any]:
    """The training configurations: "main" (madg's model), "ablation" (the base every
    variant changes) and "prototype" (the paper's preset)."""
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


#: Training episodes the data-size variants' budgets are matched to (the default study's).
DEFAULT_TRAIN = 400


def ablation_config(cfg: Any, overrides: Mapping[str, Any], full_train: int = DEFAULT_TRAIN
                    ) -> tuple[Any, int | None]:
    """An ablation's training configuration and its number of training episodes (None:
    the study's); a data-size variant's epochs, patience and validation interval
    (``val_every``) are scaled by ``full_train`` / its episodes (the same gradient steps,
    validated at the same ones)."""
    from madg.learn.config import merge

    n_train = overrides.get("train_episodes")
    if n_train:  # matched gradient steps: epochs (and patience) x 400 / n_train
        scale = max(1, full_train) / int(n_train)
        cfg = replace(cfg, epochs=max(1, round(cfg.epochs * scale)),
                      patience=max(1, round(cfg.patience * scale)) if cfg.patience else 0,
                      val_every=max(1, round(cfg.val_every * scale)))
    # Data-set overrides (training episodes, agents) are the study's business.
    rest = {k: v for k, v in overrides.items()
            if k not in ("train_episodes", "agents", "scenario")}
    nested: dict[str, Any] = {}
    for k, v in rest.items():
        head, _, tail = k.partition(".")
        nested.setdefault(head, {})[tail] = v
    return (merge(cfg, nested) if nested else cfg), n_train
