"""Commands of the learned game (issue 12): ``madg train-game`` and ``madg plot game``.

``madg train-game DATA --out RUN_DIR`` trains the learned N-agent game cost
(:func:`madg.learn.game_train.train_game_cost`) on any madg data file, with controls or
without: controls are inverted from the data's dynamics when it names built-in ones,
and latent controls are learned with a DynamicsNet otherwise (``--control-dim`` sets
their size; for known dynamics it is the model's). The run directory gets
``settings.json`` (the resolved settings), ``game_model.pt`` (a ``weights_only``
checkpoint, :mod:`madg.learn.game_checkpoint`) and ``metrics.csv`` (one row per epoch,
written as the epochs finish).

``madg plot game RUN_DIR DATA --episode E --step T --out FILE.png`` draws one agent's
learned stage cost over positions beside the true one (:mod:`madg.plotting.game`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from madg.cli.main import Command
from madg.errors import DataError, InvalidValueError
from madg.learn.game_train import GameTrainSettings

MODEL_FILE = "game_model.pt"
METRICS_FILE = "metrics.csv"
SETTINGS_FILE = "settings.json"
ENCODER_FILE = "encoder.json"


@dataclass(frozen=True)
class TrainGameSettings:
    """Train the learned N-agent game cost through the equilibrium likelihood.

    The training settings are :class:`~madg.learn.game_train.GameTrainSettings`'s fields
    (``--epochs``, ``--seed``, ``--control-dim``, ``--goal-conditioned``, ``--lr``, ...)."""

    data: tyro.conf.Positional[Path]
    """Data file (its train split trains the game)."""
    out: Path
    """Run directory: settings.json, game_model.pt, metrics.csv (and encoder.json)."""
    train: Annotated[GameTrainSettings, tyro.conf.arg(name="")] = field(
        default_factory=GameTrainSettings)
    """The training settings (written resolved to settings.json)."""
    device: str = "cpu"
    """torch device of the training ("cpu", "cuda", "cuda:1", ...): the networks, the
    embeddings and the data live there (the seeds' draws are made on the CPU). The CPU is
    the default: the LQ passes are small and sequential in time."""
    threads: int | None = 1
    """torch CPU threads (default 1, as `madg infer`: the learned game's small batched
    matrices gain nothing from more, and an epoch took 215 s instead of 5 s with torch's
    2 threads on the 2-core machine at load 8 to 10; None: torch's default)."""
    encoder: bool = True
    """After the cost, train the amortised embedding encoder of new agents' prefixes
    (:mod:`madg.learn.game_encoder`, seeded by --seed; saved in game_model.pt, its
    held-out errors in encoder.json); --no-encoder: the predictor starts from candidate
    training embeddings instead."""
    finetune: Literal["chosen", "all"] = "chosen"
    """Where there are candidates to choose from: score them with their regression
    encoders and fine-tune only the kept one's by the likelihood ("chosen"), or
    fine-tune every candidate's before scoring it ("all", the choice before the
    seventeenth session; slower by a fine-tuning per candidate)."""
    overwrite: bool = False
    """Replace a model already in --out (else an error)."""
    progress: bool = True
    """Show the progress: a bar on a terminal, one line per epoch otherwise."""


def _load(path: Path) -> Any:
    from madg.data.io import load

    if not Path(path).exists():
        raise FileNotFoundError(f"no data file {path}")
    return load(Path(path))


def resolve_game_settings(data: Any, s: GameTrainSettings) -> GameTrainSettings:
    """The settings with the dynamics mode, the control size and (with recorded
    controls or known dynamics) the anchoring made explicit for this data (what the run
    will use; written to settings.json; with latent controls an "auto" anchoring stays,
    the candidate selection says which was kept). One-line errors for a
    ``control_dim`` the data contradicts."""
    from madg.game.dynamics import dynamics_by_name
    from madg.learn.game_train import resolve_dynamics

    mode = resolve_dynamics(data, s)
    if mode == "known":
        m = int(dynamics_by_name(data.dynamics, data.dt).control_dim)
        source = f"the {data.dynamics} dynamics"
    elif data.controls is not None:
        m = int(data.controls.shape[-1])
        source = "the recorded controls"
    else:
        m = s.control_dim or 2
        source = ""
    if s.control_dim is not None and s.control_dim != m and source:
        raise InvalidValueError(f"--control-dim {s.control_dim} contradicts {source} "
                                f"({m} per agent); leave it out")
    if s.goal_conditioned and "goal" not in data.params:
        raise DataError("--goal-conditioned needs the data's goals (params['goal']); this "
                        "data set has none")
    latent = mode == "learned" and data.controls is None
    anchored = False if s.anchored == "auto" and not latent else s.anchored
    return replace(s, dynamics=mode, control_dim=m, anchored=anchored)


def _write_metrics(path: Path, history: list[Any], columns: list[str]) -> None:
    """Rewrite metrics.csv with ``history`` (temporary file, then rename)."""
    import os

    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for m in history:
            writer.writerow(dataclasses.asdict(m))
    os.replace(tmp, path)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _device(name: str) -> Any:
    """The torch device named ``name``; a one-line error for a malformed or absent one."""
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as e:
        raise InvalidValueError(f"--device {name!r} is not a torch device ({e})") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InvalidValueError(f"--device {name}: CUDA is not available on this machine")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise InvalidValueError(f"--device {name}: this machine has "
                                f"{torch.cuda.device_count()} CUDA devices")
    if dev.type not in ("cpu", "cuda"):
        raise InvalidValueError(f"--device {name}: only cpu and cuda devices are supported")
    return dev


def run_train_game(s: TrainGameSettings) -> int:
    """Train the learned N-agent game cost through the equilibrium likelihood."""
    import torch

    import madg
    from madg.data.io import write_json
    from madg.learn.game_checkpoint import save_game_model
    from madg.learn.game_encoder import EncoderSettings
    from madg.learn.game_select import train_game_model, training_epochs
    from madg.learn.game_train import EpochMetrics
    from madg.progress import Progress

    device = _device(s.device)
    if s.threads is not None:
        if s.threads < 1:
            raise InvalidValueError(f"threads must be >= 1, got {s.threads}")
        torch.set_num_threads(s.threads)
    out = Path(s.out)
    if out.exists() and not out.is_dir():
        raise InvalidValueError(f"--out {out} exists and is not a folder")
    if (out / MODEL_FILE).exists() and not s.overwrite:
        raise FileExistsError(f"{out / MODEL_FILE} exists (pass --overwrite to replace it)")
    data = _load(s.data)
    resolved = resolve_game_settings(data, s.train)
    if s.encoder:  # checked before any training (and before the run directory is made)
        from madg.data.dataset import TRAIN
        from madg.learn.game_encoder import MIN_ENCODER_EPISODES

        n_train = int((data.split == TRAIN).sum())
        if n_train < MIN_ENCODER_EPISODES:
            raise DataError(f"{s.data}: the embedding encoder needs at least "
                            f"{MIN_ENCODER_EPISODES} training episodes, the data have "
                            f"{n_train}; pass --no-encoder")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / SETTINGS_FILE, {
        "command": "train-game",
        "madg_version": madg.__version__,
        "data": str(s.data),
        "settings": _jsonable({**{k: v for k, v in dataclasses.asdict(s).items()
                                  if k != "train"}, "train": dataclasses.asdict(resolved)}),
        "data_summary": {"episodes": data.num_episodes, "agents": data.num_agents,
                         "horizon": data.horizon, "dt": data.dt, "dynamics": data.dynamics,
                         "controls_recorded": data.controls is not None},
    })
    columns = [f.name for f in dataclasses.fields(EpochMetrics)]
    # metrics.csv grows by a row per finished epoch (flushed: it can be watched, and a
    # run that stops keeps the epochs it finished)
    metrics = out / METRICS_FILE
    with metrics.open("w", newline="") as fh, Progress(
            "train-game", total=training_epochs(data, resolved), enabled=s.progress,
            every_step=True) as bar:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()

        done = [0]

        def on_epoch(m: EpochMetrics) -> None:
            writer.writerow(dataclasses.asdict(m))
            fh.flush()
            done[0] += 1
            bar.update(done[0], info=f"nll {m.nll:.4f} dyn {m.dynamics:.4f} "
                       f"skipped {m.skipped_games}")

        def log(line: str) -> None:
            always = ("recovered" in line or line.startswith(("dynamics warm-up",
                                                               "candidate")))
            if always:
                bar.log(line)
            elif not s.progress:
                print(line)

        model, enc, selection = train_game_model(
            data, resolved, EncoderSettings(seed=resolved.seed) if s.encoder else None,
            log=log, on_epoch=on_epoch, device=device, finetune=s.finetune)
    if selection is not None:
        _write_metrics(metrics, model.history, columns)  # the kept candidate's epochs
        write_json(out / SETTINGS_FILE, {**json.loads((out / SETTINGS_FILE).read_text()),
                                         "candidate_selection": _jsonable(
                                             dataclasses.asdict(selection))})
        ades = ", ".join(f"{g} {v:.4f}" if v is not None else f"{g} -"
                         for g, v in selection.val_ade.items())
        print(f"kept: {selection.chosen} ({selection.reason}; val ADE at k = "
              f"{selection.observed}: {ades})")
    if enc is not None:
        write_json(out / ENCODER_FILE, _jsonable(dataclasses.asdict(enc.metrics)))
        print(f"encoder: held-out embedding mse {enc.metrics.holdout_mse:.4f} (the mean "
              f"embedding's {enc.metrics.mean_embedding_mse:.4f})")
    save_game_model(model, out / MODEL_FILE)
    last = model.history[-1] if model.history else None
    print(f"trained {len(model.history)} epochs ({model.dynamics_name} dynamics, "
          f"{model.control_dim} controls per agent"
          + (", anchored cost" if model.cost.spec.anchored else "") + ")"
          + (f"; last nll {last.nll:.4f}" if last else "") + f"; wrote {out}")
    return 0


# ---- plot game ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PlotGameSettings:
    """Draw one agent's learned stage cost over positions beside the true one."""

    run: tyro.conf.Positional[Path]
    """Run directory of ``madg train-game`` (its game_model.pt)."""
    data: tyro.conf.Positional[Path]
    """Data file of the episode to draw."""
    out: Path
    """PNG file to write."""
    episode: int = 0
    """Episode (row of the data file)."""
    step: int = 0
    """Step whose positions place the other agents (and the agent's velocity)."""
    agent: int = 0
    """The agent whose cost is drawn."""
    resolution: int = 81
    """Grid points per axis."""
    margin: float = 2.0
    """Metres added around the episode's positions."""


def _check_figure_out(out: Path, inputs: list[Path]) -> None:
    """Before any work: ``out`` names an image format matplotlib writes (a missing or
    unknown suffix was a ValueError traceback from savefig) and can be written."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from madg.data.io import check_output

    formats = FigureCanvasAgg.get_supported_filetypes()
    if out.suffix.lstrip(".").lower() not in formats:
        raise InvalidValueError(f"--out {out}: name an image file ending in one of "
                                f"{', '.join('.' + f for f in sorted(formats))}")
    check_output(out, overwrite=True, inputs=inputs)


def run_plot_game(s: PlotGameSettings) -> int:
    """Draw one agent's learned stage cost over positions beside the true one."""
    from madg.learn.game_checkpoint import load_game_model
    from madg.plotting.game import plot_game_cost

    _check_figure_out(Path(s.out), inputs=[Path(s.data), Path(s.run) / MODEL_FILE])
    if not 0 <= s.margin < float("inf"):
        raise InvalidValueError(f"--margin must be >= 0 metres, got {s.margin}")
    model = load_game_model(Path(s.run) / MODEL_FILE)
    data = _load(s.data)
    path = plot_game_cost(model, data, s.out, episode=s.episode, step=s.step, agent=s.agent,
                          resolution=s.resolution, margin=s.margin)
    print(f"wrote {path}")
    return 0


COMMANDS = {
    "train-game": Command(TrainGameSettings, run_train_game),
    "plot game": Command(PlotGameSettings, run_plot_game),
}
