"""Evaluation commands: ``madg run`` (the whole study) and ``madg evaluate``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import tyro

from madg.cli.main import Command, config_defaults
from madg.evaluate.study.settings import BASELINES, StudySettings, load_study_config


@dataclass(frozen=True)
class RunSettings(StudySettings):
    """Run the default study: data, model, baselines, evaluation, ablations, report."""

    config: Path | None = None
    """A JSON or TOML file of study settings (names as the options here); options given
    on the command line win over it."""

    def __post_init__(self) -> None:
        # Validated by ``run`` (StudySettings), so that a bad value is one line rather
        # than tyro's box of a ValueError raised while parsing.
        pass


def run(s: RunSettings) -> int:
    """Generate data, train madg's model and the baselines, evaluate, write report/."""
    from madg.evaluate.study import run_study

    # The config file supplied the defaults the flags were parsed over (see COMMANDS),
    # so a flag given explicitly wins, even when it equals the built-in default; the
    # settings were validated when parsed, the output directory is checked before any
    # work (run_study).
    run_study(StudySettings(**{f.name: getattr(s, f.name) for f in fields(StudySettings)}))
    return 0


#: Methods of ``madg evaluate --methods``: madg's run (fitted embeddings, the mean
#: embedding) and every method the study can fit on the data set.
EVALUATE_METHODS = ("madg", "madg_mean_embedding",
                    *(b for b in BASELINES if b != "prototype"))


@dataclass(frozen=True)
class EvaluateSettings:
    """Evaluate a trained run (and other methods) on a data set's held-out agents."""

    run_dir: tyro.conf.Positional[Path]
    """The training run directory: of `madg train --out` (madg's model: the rows madg
    and madg_mean_embedding) or of `madg train-game --out` (the learned game: the row
    "learned game", its embeddings fitted on the k observed steps)."""
    data: tyro.conf.Positional[Path]
    """The data set (HDF5) to evaluate on."""
    observed: int = 10
    """k: steps observed; held-out agents' embeddings are fitted on them."""
    split: str = "test"
    """Episodes to evaluate: test (held-out agents), val, train (in-sample) or all."""
    adapt_steps: int = 150
    """Adam steps fitting each new agent's embedding."""
    methods: tuple[str, ...] = ("madg", "madg_mean_embedding", "constant_velocity", "oracle")
    """Methods to evaluate on the same episodes: madg, madg_mean_embedding, or any
    baseline of madg run (fitted here on the data set's train and val splits), e.g.
    forecaster, recurrent_bc, inverse_game, learned_game."""
    out: Path | None = None
    """Where to write metrics.json (default RUN_DIR/evaluation-<data stem>.json)."""
    overwrite: bool = False
    """Replace an existing --out file."""
    seed: int = 0
    """Seed of the embedding fits and of the methods that train."""
    radius: float | None = None
    """Agent radius r of the collision rate (two agents closer than 2r collide), in the
    data's length unit; default: the data's (its scenario's, or `madg import --radius`),
    else 0.25. The table's caption and the JSON name the one used."""

    def check(self) -> None:
        """One-line errors for bad values (called by the command before any work: tyro
        would print a ValueError raised while parsing as a box)."""
        from madg.errors import InvalidValueError

        if self.adapt_steps < 0:
            raise InvalidValueError(f"--adapt-steps must be >= 0, got {self.adapt_steps}")
        if self.observed < 1:
            raise InvalidValueError(f"--observed must be >= 1, got {self.observed}")
        if self.radius is not None and not 0 <= self.radius < float("inf"):
            raise InvalidValueError(f"--radius must be a finite number >= 0, got {self.radius}")
        bad = [m for m in self.methods if m not in EVALUATE_METHODS]
        if bad:
            raise InvalidValueError(f"unknown methods {bad}; choose from "
                                    f"{', '.join(EVALUATE_METHODS)}")
        if not self.methods:
            raise InvalidValueError("--methods names no method")


def _check_out(out: Path, overwrite: bool, inputs: Sequence[Path] = ()) -> None:
    """One-line errors before any work: an existing --out without --overwrite, a
    directory, a path below a file or in a missing folder, or one of ``inputs`` (the
    data set, the run's checkpoints: --overwrite would have replaced them)."""
    from madg.data.io import check_output
    from madg.errors import InvalidValueError

    if out.is_dir():
        raise InvalidValueError(f"--out {out} is a directory; name a file")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InvalidValueError(f"--out {out}: {parent} is a file, not a directory")
    check_output(out, overwrite, inputs=inputs)


#: The rows of a `madg train` run's model (a `madg train-game` run has its learned game).
MODEL_METHODS = ("madg", "madg_mean_embedding")


def _game_predictor(run_dir: Path, data: Any) -> Any:
    """The learned game of a `madg train-game` run directory (its game_model.pt) as a
    predictor for ``data``, or None for any other directory."""
    from madg.cli.game_commands import MODEL_FILE
    from madg.learn.game_checkpoint import load_game_model
    from madg.learn.game_predictor import GamePredictor

    path = Path(run_dir) / MODEL_FILE
    if not path.exists():
        return None
    return GamePredictor(load_game_model(path), data=data)


def evaluate(s: EvaluateSettings) -> int:
    """Metrics of a trained model (and other methods) under the evaluation protocol."""
    from rich.console import Console
    from rich.table import Table

    from madg.data import io
    from madg.data.io import write_json
    from madg.evaluate.protocol import (
        EvaluationSettings,
        check_model_data,
        check_observed,
        collision_radius,
        evaluate_predictor,
    )
    from madg.evaluate.study.methods import fit_method
    from madg.learn.checkpoint import load_run
    from madg.learn.predictor import MADGPredictor

    s.check()
    out = s.out or s.run_dir / f"evaluation-{s.data.stem}.json"
    _check_out(out, s.overwrite, inputs=[s.data, *sorted(Path(s.run_dir).glob("*.pt"))])
    data = io.load(s.data)
    check_observed(s.observed, data.horizon)
    radius = collision_radius(data, s.radius)
    ev_s = EvaluationSettings(observed=s.observed, split=s.split, radius=radius)
    k = s.observed
    evs = []
    settings: dict[str, object] = {}
    solves: dict[str, int] | None = None  # the learned game's prediction solves
    game = _game_predictor(s.run_dir, data)
    if game is not None:  # a `madg train-game` run: its learned game is the model's row
        methods = [m for m in dict.fromkeys(s.methods) if m not in MODEL_METHODS]
        if "learned_game" in methods:  # the run is the learned game: not trained again
            methods.remove("learned_game")
            Console(stderr=True).print("learned_game: the run's own learned game (row "
                                       "\"learned game\"), not trained again")
        evs.append(evaluate_predictor(game, data, ev_s, "learned game"))
        rep = game.report
        solves = {"games": rep.games, "not_converged": rep.not_converged,
                  "nonfinite_embeddings": rep.nonfinite_embeddings}
        if (line := rep.unconverged_line()) is not None:
            Console(stderr=True).print(f"learned game: {line}")
    else:
        methods = list(dict.fromkeys(s.methods))
        run_ = load_run(s.run_dir)
        check_model_data(run_.model, data, s.run_dir, s.data)
        madg = MADGPredictor(run_.model, loss=run_.config.loss, steps=s.adapt_steps,
                             seed=s.seed)
    for name in methods:
        if name == "madg":
            evs.append(evaluate_predictor(madg, data, ev_s, "madg"))
            continue
        if name == "madg_mean_embedding":
            evs.append(evaluate_predictor(replace(madg, embeddings="initial"), data, ev_s,
                                          "madg (mean embedding)"))
            continue
        if name in ("oracle", "inverse_game", "mairl_goal") and data.generation is None:
            # these need the game that generated the data
            Console(stderr=True).print(f"{name} skipped: no game is known for "
                                       f"{data.scenario!r} data")
            continue
        fitted = fit_method(name, data, k, s.seed)
        settings[name] = fitted.settings
        evs.append(evaluate_predictor(fitted.predictor, data, ev_s, name))
    stats = interval_summary(evs, data, s.split, radius)
    table = Table(title=f"madg evaluate ({s.split} split, k = {k}; 95 % intervals over "
                        f"its episodes)")
    if data.num_agents > 1:
        table.caption = f"collision: two agents closer than 2 r, r = {radius:g}"
    for col in ("method", "ADE", "FDE", "collision", "goal reach"):
        table.add_column(col)
    for ev in evs:
        iv = stats["intervals"].get(ev.method, {})
        table.add_row(ev.method, *(_cell(iv.get(m)) for m in
                                   ("ade", "fde", "collision", "goal_reach")))
    Console().print(table)
    if stats["comparisons"]:
        cmp = Table(title=f"{evs[0].method} (a) against each method (b): paired ADE "
                          f"difference a - b")
        for col in ("b", "a - b [95 %]", "verdict"):
            cmp.add_column(col)
        for row in stats["comparisons"]:
            cmp.add_row(row["against"], row["value"], row["verdict"])
        Console().print(cmp)
    write_json(out, {"settings": {k2: str(v) for k2, v in vars(s).items()},
                     "collision_radius": radius,
                     "method_settings": settings,
                     "results": [ev.metrics() for ev in evs],
                     **({} if solves is None else {"learned_game_solves": solves}), **stats})
    print(f"wrote {out}")
    return 0


def _cell(iv: list[float] | None) -> str:
    return "-" if iv is None else f"{iv[0]:.3f} [{iv[1]:.3f}, {iv[2]:.3f}]"


def interval_summary(evs: list[Any], data: Any, split: str,
                     radius: float | None = None) -> dict[str, Any]:
    """Per-episode values of each evaluation, the 95 % interval of each metric's mean
    ([estimate, low, high]: bootstrap over the episodes, Wilson's for proportions) and the
    first method against each other one (paired ADE difference and verdict)."""
    import torch

    from madg.evaluate import statistics as S
    from madg.evaluate.study.intervals import episode_metrics, values_interval

    episodes = {ev.method: episode_metrics(ev, data, split, radius) for ev in evs}
    intervals: dict[str, dict[str, list[float]]] = {}
    for method, metrics in episodes.items():
        for metric, vals in metrics.items():
            if metric in ("collision_excess", "data_goal_reach") or not vals:
                continue
            iv = values_interval(torch.tensor(vals, dtype=torch.float64), metric)
            intervals.setdefault(method, {})[metric] = [
                float(iv.estimate), float(iv.low), float(iv.high)]
    comparisons = []
    first = episodes[evs[0].method].get("ade") if evs else None
    for ev in evs[1:]:
        other = episodes[ev.method].get("ade")
        if first and other and len(other) == len(first):
            c = S.compare(first, other)
            comparisons.append({"against": ev.method, "measure": "ADE difference (a - b)",
                                "value": S.format_interval(c.difference),
                                "verdict": str(c.verdict)})
    return {"episodes": episodes, "intervals": intervals, "comparisons": comparisons}


COMMANDS = {
    "run": Command(RunSettings, run, defaults=config_defaults(RunSettings, load_study_config)),
    "evaluate": Command(EvaluateSettings, evaluate),
}
