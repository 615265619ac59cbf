"""Commands of the learning stage: ``madg train``, ``madg adapt``, ``madg plot run``."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import tyro

from madg.cli.main import Command
from madg.errors import MadgError


def _load_dataset(path: Path) -> Any:
    """A madg data file, read by the data stage's loader (madg.data.io)."""
    try:
        from madg.data import io
    except ModuleNotFoundError as e:
        if e.name == "madg.data.io":
            raise MadgError("reading data files needs madg.data.io, which this install "
                            "lacks") from e
        raise
    if not Path(path).exists():
        raise FileNotFoundError(f"no data file {path}")
    load = getattr(io, "load_dataset", None) or io.load
    return load(Path(path))


@dataclass(frozen=True)
class TrainSettings:
    """Train the paper's model (policy, cost, dynamics, embeddings) on a data set."""

    data: tyro.conf.Positional[Path]
    """Data file (train split trains, val split validates)."""
    out: Path
    """Run directory for checkpoints, metrics.csv, settings.json and figures."""
    preset: Literal["default", "prototype", "quick"] = "default"
    """Base configuration: the working model, the paper's prototype (reproduce mode,
    for the maxent-madg data), or a tiny quick one."""
    config: Path | None = None
    """JSON file of settings overriding the preset (keys of TrainConfig; "model" and
    "loss" may be nested objects)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint (its own settings)."""
    device: str = "cpu"
    """cpu or cuda (cuda:N)."""
    seed: int | None = None
    """Seed (default the preset's, 0)."""
    epochs: int | None = None
    """Most epochs."""
    batch_size: int | None = None
    """Windows per optimiser step."""
    lr: float | None = None
    """Peak learning rate."""
    dynamics: Literal["learned", "known"] | None = None
    """DynamicsNet or the data's known dynamics model."""
    policy: Literal["joint", "ego"] | None = None
    """Joint PolicyNet (the paper's) or the ego-centric shared one."""
    logdet: Literal["diagonal", "exact"] | None = None
    """Log-determinant of the ECE term: product of the diagonal or exact."""
    embedding: Literal["auto", "episode", "identity", "index"] | None = None
    """What an embedding belongs to."""
    rollout_steps: int | None = None
    """Window length of the multi-step rollout loss (1: one-step)."""
    w_dynamics: float | None = None
    """Weight of the dynamics loss."""
    w_entropy: float | None = None
    """Weight of the ECE entropy (log-determinant) term."""
    w_ece: float | None = None
    """Weight of the ECE cost term."""
    w_acceleration: float | None = None
    """Weight of the acceleration loss."""
    w_embedding: float | None = None
    """Weight of the embedding loss."""
    threads: int | None = None
    """torch CPU threads (default torch's)."""
    progress: bool = True
    """Show a progress bar with every loss term."""
    figures: bool = True
    """Write Fig. 4 and Fig. 5 into the run directory."""


_MODEL_FLAGS = {"dynamics": "dynamics", "policy": "policy", "embedding": "embedding"}
_LOSS_FLAGS = {"logdet": "logdet", "rollout_steps": "rollout_steps", "w_dynamics": "dynamics",
               "w_entropy": "entropy", "w_ece": "ece", "w_acceleration": "acceleration",
               "w_embedding": "embedding"}
_TOP_FLAGS = ("seed", "epochs", "batch_size", "lr")


def train_config(s: TrainSettings) -> Any:
    """The TrainConfig the settings ask for: preset, then --config, then flags."""
    from madg.learn.config import load_config_file, merge
    from madg.learn.presets import preset

    cfg = preset(s.preset)
    if s.config is not None:
        cfg = merge(cfg, load_config_file(s.config))
    over: dict[str, Any] = {k: getattr(s, k) for k in _TOP_FLAGS if getattr(s, k) is not None}
    model = {v: getattr(s, k) for k, v in _MODEL_FLAGS.items() if getattr(s, k) is not None}
    loss = {v: getattr(s, k) for k, v in _LOSS_FLAGS.items() if getattr(s, k) is not None}
    over["device"] = s.device
    if model:
        over["model"] = model
    if loss:
        over["loss"] = loss
    return merge(cfg, over)


def run_train(s: TrainSettings) -> int:
    """Train the paper's model (policy, cost, dynamics, embeddings) on a data set."""
    import torch

    from madg.learn.train import train

    if s.threads is not None:
        torch.set_num_threads(s.threads)
    if s.resume:
        given = [k for k in (*_TOP_FLAGS, *_MODEL_FLAGS, *_LOSS_FLAGS, "config")
                 if getattr(s, k) is not None]
        if given or s.preset != "default":
            raise MadgError("--resume continues the run with its own settings; drop "
                            + ", ".join(f"--{k.replace('_', '-')}" for k in given or ["preset"]))
    cfg = train_config(s)
    data = _load_dataset(s.data)
    extra = {"command": {k: (str(v) if isinstance(v, Path) else v)
                         for k, v in dataclasses.asdict(s).items()}}
    result = train(data, cfg, s.out, resume=s.resume, progress=s.progress,
                   log=None if s.progress else print, extra_settings=extra)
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

    torch.manual_seed(s.seed)
    run = load_run(s.run, s.checkpoint)
    data = _load_dataset(s.data)
    if s.split != "all":
        data = data.split_subset(s.split)
    if data.num_episodes == 0:
        raise MadgError(f"the data has no {s.split} episodes")
    terms = run.config.adapt_terms if s.terms == "run" else s.terms
    res = adapt(run.model, data, observed=s.observed, steps=s.steps, lr=s.lr,
                loss=run.config.loss, refit_known=s.refit_known, terms=terms)
    fitted, mean = res.errors(), res.errors(initial=True)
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
    "train": Command(settings=TrainSettings, run=run_train,
                     help="Train the paper's model (policy, cost, dynamics, embeddings)."),
    "adapt": Command(settings=AdaptSettings, run=run_adapt,
                     help="Fit embeddings for new agents on k steps and predict the rest."),
    "plot run": Command(settings=PlotRunSettings, run=run_plot_run,
                        help="Plot a training run: Fig. 4 losses and Fig. 5 predictions."),
}
