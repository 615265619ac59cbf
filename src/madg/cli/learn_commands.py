"""Commands of the learning stage: ``madg train``, ``madg adapt``, ``madg plot run``."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from madg.cli.main import Command
from madg.errors import DataError, InvalidValueError, MadgError, NonFiniteError
from madg.learn.config import TrainConfig


def _load_dataset(path: Path) -> Any:
    """A madg data file (madg.data.io)."""
    from madg.data.io import load

    if not Path(path).exists():
        raise FileNotFoundError(f"no data file {path}")
    return load(Path(path))


@dataclass(frozen=True)
class TrainSettings:
    """Train the paper's model (policy, cost, dynamics, embeddings) on a data set.

    The training settings are :class:`~madg.learn.config.TrainConfig`'s fields: the
    top-level ones as ``--epochs``, ``--lr``, ..., the networks' as ``--model.FIELD``
    and the losses' as ``--loss.FIELD`` (the common ones also as ``--dynamics``,
    ``--policy``, ``--embedding``, ``--logdet``, ``--rollout-steps`` and ``--w-TERM``).
    Their defaults are the preset's, then the --config file's; a flag always wins."""

    data: tyro.conf.Positional[Path]
    """Data file (train split trains, val split validates)."""
    out: Path
    """Run directory for checkpoints, metrics.csv, settings.json and figures."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="")] = field(default_factory=TrainConfig)
    """The training run's settings (written to the run's settings.json)."""
    preset: Literal["default", "prototype", "quick"] = "default"
    """Base configuration: the working model, the paper's prototype (reproduce mode,
    for the maxent-madg data), or a tiny quick one."""
    config: Path | None = None
    """JSON file of settings overriding the preset (keys of TrainConfig; "model" and
    "loss" may be nested objects); flags override the file."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint (its own settings; only
    --device may differ)."""
    threads: int | None = None
    """torch CPU threads (default torch's)."""
    progress: bool = True
    """Show the progress with every loss term (a bar on a terminal, a line per epoch
    otherwise)."""
    figures: bool = True
    """Write Fig. 4 and Fig. 5 into the run directory."""


def _run_config(out: Path) -> TrainConfig | None:
    """The settings of the run in ``out`` (None when there is no checkpoint)."""
    from madg.learn.checkpoint import load_checkpoint

    path = Path(out) / "last.pt"
    if not path.exists():
        return None
    try:
        return TrainConfig.from_dict(load_checkpoint(path)["config"])
    except MadgError as e:
        raise DataError(f"corrupt checkpoint {path}: {e}") from e


def train_defaults(args: Sequence[str]) -> TrainSettings:
    """The settings ``args`` are parsed over: the preset, updated by the --config file;
    with --resume, the run's own settings."""
    from madg.cli.main import option_flag, option_value
    from madg.learn.config import load_config_file, merge
    from madg.learn.presets import preset

    cfg = preset(option_value(args, "preset") or "default")
    config = option_value(args, "config")
    if config is not None:
        cfg = merge(cfg, load_config_file(Path(config)))
    out = option_value(args, "out")
    if option_flag(args, "resume") and out is not None:
        cfg = _run_config(Path(out)) or cfg
    return TrainSettings(data=tyro.MISSING, out=tyro.MISSING, train=cfg)


def _changed(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Flags (``--epochs``, ``--model.policy-hidden``) of the fields where the
    settings dataclasses ``a`` and ``b`` differ."""
    out: list[str] = []
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x):
            out += _changed(x, y, f"{prefix}{f.name}.")
        elif x != y:
            out.append(f"--{prefix}{f.name.replace('_', '-')}")
    return out


def run_train(s: TrainSettings) -> int:
    """Train the paper's model (policy, cost, dynamics, embeddings) on a data set."""
    import torch

    from madg.learn.train import train

    if s.threads is not None:
        if s.threads < 1:
            raise InvalidValueError(f"threads must be >= 1, got {s.threads}")
        torch.set_num_threads(s.threads)
    cfg = s.train
    if s.resume:
        own = _run_config(s.out)
        given = [f"--{k}" for k in ("preset", "config")
                 if getattr(s, k) != getattr(TrainSettings, k)]
        if own is not None:
            given += _changed(replace(cfg, device=own.device), own)
        if given:
            raise MadgError("--resume continues the run with its own settings; drop "
                            + ", ".join(given))
    data = _load_dataset(s.data)
    extra = {"command": {k: (str(v) if isinstance(v, Path) else v)
                         for k, v in dataclasses.asdict(s).items() if k != "train"}}
    existed = s.out.exists()
    try:
        result = train(data, cfg, s.out, resume=s.resume, progress=s.progress,
                       log=None if s.progress else print, extra_settings=extra)
    except BaseException:
        # A run that failed (or was interrupted) before its first file leaves no folder.
        if not existed and s.out.is_dir() and not any(s.out.iterdir()):
            s.out.rmdir()
        raise
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 reports
        return 0
    if s.figures and result.history:
        from madg.plotting.learn import plot_run

        for p in plot_run(s.out):
            print(f"wrote {p}")
    best = result.history[result.best_epoch - 1] if result.best_epoch else {}
    metric = result.config.early_stopping_metric
    print(f"trained {result.epochs} epochs ({result.stopped}) in {result.seconds:.1f} s; "
          f"best epoch {result.best_epoch}"
          + (f": {metric} {best[metric]:.4g}" if metric in best else "")
          + f"; run in {s.out}")
    return 0


@dataclass(frozen=True)
class AdaptSettings:
    """Fit embeddings for new agents on their first k steps and predict the rest."""

    run: tyro.conf.Positional[Path]
    """Run directory of a trained model."""
    data: tyro.conf.Positional[Path]
    """Data file with the episodes to adapt to."""
    out: Path
    """Output directory (adapt.pt, adapt.json, fig5_predictions.png)."""
    split: Literal["test", "val", "train", "all"] = "test"
    """Which episodes of the data."""
    observed: int = 10
    """Steps k observed (the embeddings are fitted on steps 0..k)."""
    steps: int = 100
    """Adam steps of the fit."""
    lr: float = 0.05
    """Learning rate of the fit."""
    checkpoint: Literal["best", "last"] = "best"
    """Which checkpoint of the run."""
    refit_known: bool = False
    """Also refit agents the model has an embedding for (known identity or index)."""
    terms: Literal["run", "all", "prediction"] = "run"
    """Fitting loss: the run's adapt_terms, the training loss, or its prediction terms."""
    seed: int = 0
    """Seed (the fit itself is deterministic)."""
    figures: bool = True
    """Plot the first episodes' predictions."""


def run_adapt(s: AdaptSettings) -> int:
    """Fit embeddings for new agents on their first k steps and predict the rest."""
    import torch

    from madg.learn.adapt import adapt
    from madg.learn.checkpoint import atomic_write_bytes, load_run, write_json

    # Every setting is checked before any work, and --out made only once there is a result.
    if s.steps < 0:
        raise InvalidValueError(f"steps must be >= 0, got {s.steps}")
    if not 0 < s.lr < math.inf:
        raise InvalidValueError(f"lr must be a finite number > 0, got {s.lr}")
    if s.observed < 1:
        raise InvalidValueError(f"observed must be >= 1, got {s.observed}")
    if s.out.exists() and not s.out.is_dir():
        raise FileExistsError(f"--out {s.out} is a file, not a folder")
    torch.manual_seed(s.seed)
    if s.checkpoint == "best" and (s.run / "last.pt").exists() and not (s.run / "best.pt").exists():
        raise FileNotFoundError(f"{s.run} has no best.pt (no epoch was validated as best); "
                                "pass --checkpoint last to use last.pt")
    run = load_run(s.run, s.checkpoint, fallback=False)
    data = _load_dataset(s.data)
    if s.split != "all":
        data = data.split_subset(s.split)
    if data.num_episodes == 0:
        raise MadgError(f"the data has no {s.split} episodes")
    terms = run.config.adapt_terms if s.terms == "run" else s.terms
    res = adapt(run.model, data, observed=s.observed, steps=s.steps, lr=s.lr,
                loss=run.config.loss, refit_known=s.refit_known, terms=terms)
    fitted, mean = res.errors(), res.errors(initial=True)
    if not all(math.isfinite(v) for v in fitted.values()):
        raise NonFiniteError(f"the embedding fit diverged (ADE {fitted.get('ade')}, not finite);"
                             f" use a smaller --lr than {s.lr:g}")
    s.out.mkdir(parents=True, exist_ok=True)
    out = {"embeddings": res.embeddings.cpu(), "initial": res.initial.cpu(),
           "fitted": res.fitted.cpu(), "states": res.states.cpu(),
           "predicted": res.predicted.cpu(),
           "predicted_mean_embedding": res.predicted_initial.cpu(),
           "observed": s.observed, "split": s.split, "dt": float(data.dt)}
    atomic_write_bytes(s.out / "adapt.pt", lambda p: torch.save(out, p))
    write_json(s.out / "adapt.json", {
        "settings": {k: (str(v) if isinstance(v, Path) else v)
                     for k, v in dataclasses.asdict(s).items()},
        "checkpoint": str(run.path), "episodes": data.num_episodes,
        "fitted": fitted, "mean_embedding": mean,
    })
    print(f"{data.num_episodes} episodes, k={s.observed}: ADE {fitted['ade']:.4f} "
          f"(mean embedding {mean['ade']:.4f}), FDE {fitted['fde']:.4f} "
          f"(mean embedding {mean['fde']:.4f}); wrote {s.out / 'adapt.pt'}")
    if s.figures:
        from madg.plotting.learn import PREDICTION_FIGURE, plot_predictions

        sel = {k: (v[:4] if isinstance(v, torch.Tensor) and v.ndim == 4 else v)
               for k, v in out.items()}
        print(f"wrote {plot_predictions(sel, s.out / PREDICTION_FIGURE)}")
    return 0


@dataclass(frozen=True)
class PlotRunSettings:
    """Plot a training run: Fig. 4 (losses per epoch) and Fig. 5 (predictions)."""

    run: tyro.conf.Positional[Path]
    """Run directory."""
    out: Path | None = None
    """Where to write the figures (default the run directory)."""


def run_plot_run(s: PlotRunSettings) -> int:
    """Plot a training run: Fig. 4 (losses per epoch) and Fig. 5 (predictions)."""
    from madg.plotting.learn import plot_run

    for p in plot_run(s.run, s.out):
        print(f"wrote {p}")
    return 0


COMMANDS = {
    "train": Command(settings=TrainSettings, run=run_train, defaults=train_defaults,
                     help="Train the paper's model (policy, cost, dynamics, embeddings)."),
    "adapt": Command(settings=AdaptSettings, run=run_adapt,
                     help="Fit embeddings for new agents on k steps and predict the rest."),
    "plot run": Command(settings=PlotRunSettings, run=run_plot_run,
                        help="Plot a training run: Fig. 4 losses and Fig. 5 predictions."),
}
