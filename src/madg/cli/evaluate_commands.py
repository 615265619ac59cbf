"""Evaluation commands: ``madg run`` (the whole study) and ``madg evaluate``."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import tyro

from madg.cli.main import Command, config_defaults
from madg.evaluate.study.settings import StudySettings, load_study_config


@dataclass(frozen=True)
class RunSettings(StudySettings):
    """Run the default study: data, model, baselines, evaluation, ablations, report."""

    config: Path | None = None
    """A JSON or TOML file of study settings (names as the options here); options given
    on the command line win over it."""


def run(s: RunSettings) -> int:
    """Generate data, train madg's model and the baselines, evaluate, write report/."""
    from madg.evaluate.study import run_study

    # The config file supplied the defaults the flags were parsed over (see COMMANDS),
    # so a flag given explicitly wins, even when it equals the built-in default.
    run_study(StudySettings(**{f.name: getattr(s, f.name) for f in fields(StudySettings)}))
    return 0


@dataclass(frozen=True)
class EvaluateSettings:
    """Evaluate a trained run on a data set's held-out agents."""

    run_dir: tyro.conf.Positional[Path]
    """The training run directory (madg train --out)."""
    data: tyro.conf.Positional[Path]
    """The data set (HDF5) to evaluate on."""
    observed: int = 10
    """k: steps observed; held-out agents' embeddings are fitted on them."""
    split: str = "test"
    """Episodes to evaluate: test (held-out agents), val, train (in-sample) or all."""
    adapt_steps: int = 150
    """Adam steps fitting each new agent's embedding."""
    baselines: bool = True
    """Also evaluate constant velocity and the true-cost oracle on the same episodes."""
    out: Path | None = None
    """Where to write metrics.json (default RUN_DIR/evaluation-<data stem>.json)."""
    seed: int = 0
    """Seed of the embedding fits."""


def evaluate(s: EvaluateSettings) -> int:
    """Metrics of a trained model (and simple baselines) under the evaluation protocol."""
    from rich.console import Console
    from rich.table import Table

    from madg.data import io
    from madg.data.io import write_json
    from madg.evaluate.baselines import ConstantVelocity, Oracle
    from madg.evaluate.protocol import (
        EvaluationSettings,
        check_model_data,
        check_observed,
        evaluate_predictor,
    )
    from madg.learn.checkpoint import load_run
    from madg.learn.predictor import MADGPredictor

    data = io.load(s.data)
    run_ = load_run(s.run_dir)
    check_model_data(run_.model, data, s.run_dir, s.data)
    check_observed(s.observed, data.horizon)
    ev_s = EvaluationSettings(observed=s.observed, split=s.split)
    k = s.observed
    madg = MADGPredictor(run_.model, loss=run_.config.loss, steps=s.adapt_steps, seed=s.seed)
    evs = [evaluate_predictor(madg, data, ev_s, "madg"),
           evaluate_predictor(replace(madg, embeddings="initial"), data, ev_s,
                              "madg (mean embedding)")]
    if s.baselines:
        evs.append(evaluate_predictor(ConstantVelocity(), data, ev_s, "constant_velocity"))
        if data.generation is not None:
            evs.append(evaluate_predictor(Oracle(data), data, ev_s, "oracle"))
        else:  # the oracle needs the game that generated the data
            Console(stderr=True).print(f"oracle skipped: no game is known for "
                                       f"{data.scenario!r} data")
    table = Table(title=f"madg evaluate ({s.split} split, k = {k})")
    for col in ("method", "ADE", "FDE", "collision", "goal reach"):
        table.add_column(col)
    for ev in evs:
        table.add_row(ev.method, f"{ev.ade:.3f}", f"{ev.fde:.3f}",
                      "-" if ev.collision_rate is None else f"{ev.collision_rate:.3f}",
                      "-" if ev.goal_reach_rate is None else f"{ev.goal_reach_rate:.3f}")
    Console().print(table)
    out = s.out or s.run_dir / f"evaluation-{s.data.stem}.json"
    write_json(out, {"settings": {k2: str(v) for k2, v in vars(s).items()},
                     "results": [ev.metrics() for ev in evs]})
    print(f"wrote {out}")
    return 0


COMMANDS = {
    "run": Command(RunSettings, run, defaults=config_defaults(RunSettings, load_study_config)),
    "evaluate": Command(EvaluateSettings, evaluate),
}
