"""Training: mini-batches of windows from all training episodes, validation on held-out
agents, checkpoints, resume, early stopping, and data-parallel training.

One epoch is a pass over every window of every training episode in a seeded random
order (drop-last batches). After each epoch the validation protocol runs: the
embeddings of validation agents the model has no row for are fitted on the first k
steps of their episodes (networks frozen, warm-started from the previous epoch), then
every loss term is measured on the remaining steps and the model is rolled out from
step k (val_ade, val_fde: mean and final position error). The best epoch by
``early_stopping_metric`` is kept in best.pt; last.pt is written every epoch.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, MadgError, NonFiniteError
from madg.learn import distributed as D
from madg.learn.adapt import (
    adaptation_loss,
    fit_embeddings,
    initial_embeddings,
    position_errors,
    predict,
)
from madg.learn.checkpoint import (
    METRICS_FILE,
    atomic_write_bytes,
    check_run_dir,
    data_fingerprint,
    load_checkpoint,
    read_metrics_csv,
    same_data,
    save_checkpoint,
    write_json,
    write_metrics_csv,
)
from madg.learn.config import LossConfig, TrainConfig
from madg.learn.losses import compute_losses
from madg.learn.model import MADGModel, ModelSpec, compute_stats
from madg.learn.windows import Batch, Episodes, build_spec, gather, prepare, window_starts
from madg.progress import Progress

__all__ = ["METRICS_FILE", "PREDICTIONS_FILE", "SETTINGS_FILE", "TrainResult",
           "read_metrics_csv", "train", "write_metrics_csv"]

SETTINGS_FILE = "settings.json"
PREDICTIONS_FILE = "predictions.pt"


@dataclass(frozen=True)
class TrainResult:
    """The outcome of :func:`train`.

    Attributes:
        model: the model with the best epoch's weights (eval mode).
        config: the settings used.
        spec: the model spec.
        history: one dict per epoch (the rows of metrics.csv).
        best_epoch: the epoch whose weights ``model`` holds (1-based; 0: the initial).
        epochs: epochs completed.
        stopped: "early_stopping" or "max_epochs".
        run_dir: where the run was written (None: nothing written).
        seconds: wall-clock time of this call.
        val_embeddings: (E_val, N, d) the validation agents' embeddings.
    """

    model: MADGModel
    config: TrainConfig
    spec: ModelSpec
    history: list[dict[str, float]]
    best_epoch: int
    epochs: int
    stopped: str
    run_dir: Path | None
    seconds: float
    val_embeddings: Tensor | None = field(default=None, repr=False)


class _Objective(nn.Module):
    """The loss as a module, so DDP sees one forward per step."""

    def __init__(self, model: MADGModel, loss: LossConfig) -> None:
        super().__init__()
        self.model, self.loss = model, loss

    def forward(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        out = compute_losses(self.model, batch, self.model.embeddings(batch.slots), self.loss)
        return out.total, out.terms, out.metrics


def _dtype(name: str) -> torch.dtype:
    return torch.float64 if name == "float64" else torch.float32


def _device(name: str, info: D.DistInfo) -> torch.device:
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise MadgError(f"device {name!r} requested but CUDA is not available")
        if info.enabled and name == "cuda":
            return torch.device(f"cuda:{info.local_rank}")
    elif name != "cpu":
        raise MadgError(f"unknown device {name!r}; use cpu or cuda")
    return torch.device(name)


def build_optimizer(model: MADGModel, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW (or Adam): weight decay on the networks' weight matrices only; the
    embedding table at ``embedding_lr`` times the learning rate."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    emb: list[nn.Parameter] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if name.startswith("embeddings"):
            emb.append(p)
        else:
            (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": config.weight_decay, "lr_scale": 1.0},
              {"params": no_decay, "weight_decay": 0.0, "lr_scale": 1.0},
              {"params": emb, "weight_decay": 0.0, "lr_scale": config.embedding_lr}]
    if config.optimizer == "adam":
        return torch.optim.Adam(groups, lr=config.lr)
    return torch.optim.AdamW(groups, lr=config.lr)


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """Linear warm-up then cosine decay to lr * lr_final (or constant)."""
    if config.schedule == "constant":
        return config.lr
    total = max(1, config.epochs * steps_per_epoch)
    warm = max(1, int(round(config.warmup_epochs * steps_per_epoch)))
    if step < warm:
        return config.lr * (step + 1) / warm
    frac = min(1.0, (step - warm) / max(1, total - warm))
    cos = 0.5 * (1 + math.cos(math.pi * frac))
    return config.lr * (config.lr_final + (1 - config.lr_final) * cos)


def _check_ece(spec: ModelSpec, loss: LossConfig, learned_dynamics: bool) -> None:
    # State-only data under unknown dynamics: the ECE terms score the latent controls
    # that explain each transition under the DynamicsNet (losses.latent_controls).
    if spec.controls == "none" and not learned_dynamics and (loss.ece > 0 or loss.entropy > 0):
        raise DataError(
            "the ECE loss needs demonstrated controls: the data has none and the model "
            "has no dynamics network to infer them; set loss.ece and loss.entropy to 0"
        )


@torch.no_grad()
def evaluate_windows(model: MADGModel, episodes: Episodes, emb: Tensor, loss: LossConfig,
                     t_min: int, chunk: int = 4096) -> dict[str, float]:
    """Mean of every loss term and metric over all windows of length L starting at
    t_min or later, with per-episode embeddings emb (E, N, d)."""
    L = loss.rollout_steps
    ep, t0 = window_starts(episodes.num_episodes, episodes.horizon, L, t_min,
                           device=emb.device)
    sums: dict[str, float] = {}
    count = 0
    for s in range(0, ep.numel(), chunk):
        e, t = ep[s : s + chunk], t0[s : s + chunk]
        out = compute_losses(model, gather(episodes, e, t, L), emb[e], loss)
        w = e.numel()
        for k, v in {"total": out.total, **out.terms, **out.metrics}.items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
        count += w
    return {k: v / count for k, v in sums.items()}


def validate(model: MADGModel, episodes: Episodes, emb: Tensor, config: TrainConfig
             ) -> tuple[dict[str, float], Tensor]:
    """The validation protocol (module docstring): returns the metrics and the fitted
    validation embeddings."""
    k = config.val_observed
    T = episodes.horizon
    L = config.loss.rollout_steps
    if k + L > T:
        raise DataError(f"validation episodes have {T} steps: val_observed={k} plus "
                        f"rollout_steps={L} leaves none to validate on")
    mask = episodes.slots < 0
    emb, _ = fit_embeddings(model, episodes, emb, mask,
                            adaptation_loss(config.loss, config.adapt_terms),
                            config.val_adapt_steps, config.val_adapt_lr, k)
    metrics = evaluate_windows(model, episodes, emb, config.loss, k)
    pred = predict(model, episodes.states, emb, k)
    err = position_errors(pred, episodes.states)[:, k + 1 :]
    metrics["ade"] = float(err.mean())
    metrics["fde"] = float(err[:, -1].mean())
    return metrics, emb


def _short(metrics: dict[str, float], prefix: str) -> str:
    names = {"total": "tot", "dynamics": "dyn", "acceleration": "acc", "embedding": "emb",
             "ece": "ece", "entropy": "ent", "ade": "ade"}
    return " ".join(f"{v}={metrics[prefix + k]:.3g}" for k, v in names.items()
                    if prefix + k in metrics)


def _improved(value: float, best: float, min_delta: float) -> bool:
    if not math.isfinite(value):
        return False
    if not math.isfinite(best):
        return True
    return value < best - min_delta * abs(best)


def train(
    data: Dataset,
    config: TrainConfig | None = None,
    run_dir: Path | str | None = None,
    *,
    resume: bool = False,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    extra_settings: dict[str, Any] | None = None,
) -> TrainResult:
    """Train the model on the train split of ``data``, validating on its val split.

    Args:
        data: episodes with splits (see :class:`madg.data.Dataset`).
        config: settings (default :class:`TrainConfig`); with ``resume`` the run's own
            settings are used (only ``device`` is taken from ``config``).
        run_dir: where checkpoints, metrics and predictions go (None: nowhere; then
            ``resume`` is impossible).
        resume: continue the run in ``run_dir`` from its last.pt (identical to a run
            that was never interrupted).
        progress: show the progress (a rich bar on a terminal, a line per epoch
            otherwise).
        log: called with one line per epoch.
        extra_settings: written into settings.json beside the config.

    Raises:
        DataError: no training episodes, a data set that does not fit the run,
            a corrupt checkpoint.
        NonFiniteError: a loss became NaN/inf; the last good checkpoint is kept.
    """
    t_start = time.perf_counter()
    config = config or TrainConfig()
    info = D.setup(config.device)
    try:
        return _train(data, config, None if run_dir is None else Path(run_dir), resume,
                      progress and info.is_main, log if info.is_main else None,
                      extra_settings or {}, info, t_start)
    finally:
        D.teardown(info)


def _train(data: Dataset, config: TrainConfig, run_dir: Path | None, resume: bool,
           show: bool, log: Callable[[str], None] | None, extra: dict[str, Any],
           info: D.DistInfo, t_start: float) -> TrainResult:
    ckpt: dict[str, Any] | None = None
    if data.num_agents < 1:
        raise DataError("the data set has no agents (N = 0)")
    if data.state_dim < 2:
        raise DataError(f"the states have {data.state_dim} entry per agent; the model needs "
                        "at least the planar position (x, y) first")
    if resume:
        if run_dir is None:
            raise MadgError("resume needs a run directory")
        ckpt = load_checkpoint(run_dir / "last.pt")
        try:
            config = replace(TrainConfig.from_dict(ckpt["config"]), device=config.device)
        except MadgError as e:
            raise DataError(f"corrupt checkpoint {run_dir / 'last.pt'}: {e}") from e
        if not same_data(ckpt.get("data"), data):
            raise DataError(f"the data differs from the data the run in {run_dir} was "
                            f"trained on (episodes, sizes or values)")
    elif run_dir is not None and info.is_main:
        check_run_dir(run_dir)
    device = _device(config.device, info)
    dtype = _dtype(config.dtype)
    train_ds = data.split_subset("train")
    val_ds = data.split_subset("val")
    if val_ds.num_episodes == 0:
        raise DataError("the data set has no validation episodes (split 1)")
    spec = build_spec(train_ds, config.model)
    if ckpt is not None and ModelSpec.from_dict(ckpt["spec"]) != spec:
        raise DataError("the data does not fit the run's model (agents, sizes or embeddings)")
    _check_ece(spec, config.loss, config.model.dynamics == "learned")
    L = config.loss.rollout_steps
    if train_ds.horizon <= L:
        raise DataError(f"rollout_steps={L} needs episodes longer than {train_ds.horizon} steps")
    if config.val_observed + L > val_ds.horizon:
        raise DataError(f"validation episodes have {val_ds.horizon} steps: val_observed="
                        f"{config.val_observed} plus rollout_steps={L} leaves none to "
                        "validate on")
    # Every check passed: only now does the run directory come to exist.
    if run_dir is not None and info.is_main and not resume:
        run_dir.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(config.seed)
    ep_train = prepare(train_ds, spec, True, dtype, device)
    ep_val = prepare(val_ds, spec, False, dtype, device)
    stats = compute_stats(ep_train.states.cpu(), None if ep_train.controls is None
                          else ep_train.controls.cpu(), spec.dynamics, spec.dt, spec.control_dim)
    model = MADGModel(config.model, spec, stats).to(device=device, dtype=dtype)
    optimizer = build_optimizer(model, config)
    t_min = 1 if model.velocity(ep_train.states[:1, :1]) is None else 0
    w_ep, w_t0 = window_starts(ep_train.num_episodes, ep_train.horizon, L, t_min, device=device)
    W = int(w_ep.numel())
    B = min(config.batch_size, W)
    if B % info.world:
        raise MadgError(f"batch_size {B} is not divisible by the {info.world} processes")
    Bl = B // info.world
    nb = W // B
    val_emb = initial_embeddings(model, ep_val.slots)
    N_agents, K_samples = ep_train.states.shape[2], config.loss.correction_samples
    sampler = (config.loss.correction > 0 and config.loss.ece > 0 and config.loss.entropy > 0
               and ep_train.controls is not None)
    history: list[dict[str, float]] = []
    start_epoch, best_epoch, bad_epochs = 0, 0, 0
    best_value = math.inf
    best_state: dict[str, Tensor] | None = None
    best_val_emb = val_emb
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        if best_epoch_path(run_dir).exists():
            best = load_checkpoint(best_epoch_path(run_dir), map_location=device)
            best_state = best["model"]
            best_val_emb = best["val_embeddings"].to(device=device, dtype=dtype)
        optimizer.load_state_dict(ckpt["optimizer"])
        val_emb = ckpt["val_embeddings"].to(device=device, dtype=dtype)
        history = list(ckpt["history"])
        start_epoch, best_epoch = int(ckpt["epoch"]), int(ckpt["best_epoch"])
        best_value, bad_epochs = float(ckpt["best_value"]), int(ckpt["bad_epochs"])
    objective: nn.Module = _Objective(model, config.loss)
    if info.enabled:
        cost_used = config.loss.ece > 0 or config.loss.entropy > 0
        objective = nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=not cost_used,
        )

    def state(epoch: int) -> dict[str, Any]:
        return {
            "config": config.to_dict(), "spec": spec.to_dict(), "data": data_fingerprint(data),
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch,
            "best_epoch": best_epoch, "best_value": best_value, "bad_epochs": bad_epochs,
            "val_embeddings": val_emb.detach().cpu(), "history": history,
        }

    if run_dir is not None and info.is_main and ckpt is None:
        write_json(run_dir / SETTINGS_FILE, {
            "train": config.to_dict(), "spec": spec.to_dict(), "data": data_fingerprint(data),
            **extra,
        })
        save_checkpoint(run_dir / "last.pt", state(0))  # a good state exists from the start
    D.barrier(info)

    # A bar on a terminal; otherwise a line per epoch.
    bar = Progress("train", config.epochs, completed=start_epoch, enabled=show,
                   every_step=True)
    stopped = "max_epochs"
    metric = config.early_stopping_metric
    try:
        for epoch in range(start_epoch, config.epochs):
            t_epoch = time.perf_counter()
            model.train()
            gen = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
            perm = torch.randperm(W, generator=gen).to(device)
            sums: dict[str, Tensor] = {}
            for b in range(nb):
                local = slice(info.rank * Bl, (info.rank + 1) * Bl)
                idx = perm[b * B : (b + 1) * B][local]
                batch = gather(ep_train, w_ep[idx], w_t0[idx], L)
                if sampler:  # the ECE sampler's draws, for the global batch (DDP-exact)
                    seed_b = config.seed * 1_000_003 + epoch * 10_007 + b
                    g_b = torch.Generator().manual_seed(seed_b)
                    noise = torch.randn(B, L, N_agents, K_samples, spec.control_dim,
                                        generator=g_b, dtype=dtype)[local]
                    batch = replace(batch, noise=noise.to(device))
                lr = learning_rate(config, epoch * nb + b, nb)
                for g in optimizer.param_groups:
                    g["lr"] = lr * g["lr_scale"]
                total, terms, mets = objective(batch)
                finite = D.all_true(bool(torch.isfinite(total)), info, device)
                if finite:
                    optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    clip = config.grad_clip if config.grad_clip > 0 else math.inf
                    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
                    finite = D.all_true(bool(torch.isfinite(gnorm)), info, device)
                if not finite:
                    bad = [k for k, v in terms.items() if not torch.isfinite(v)] or ["gradient"]
                    raise NonFiniteError(
                        f"loss term {', '.join(bad)} became non-finite at epoch {epoch + 1}, "
                        f"step {b + 1}; training stopped"
                        + (f"; the last good checkpoint (epoch {epoch}) is kept in "
                           f"{run_dir / 'last.pt'}" if run_dir is not None else "")
                    )
                optimizer.step()
                mets = {**mets, "grad_norm": gnorm.detach()}
                for k, v in {"total": total, **terms, **mets}.items():
                    sums[k] = sums.get(k, 0.0) + v.detach()
                if show and (b % 10 == 0 or b == nb - 1):
                    bar.update(info=_short({k: float(v) / (b + 1) for k, v in sums.items()}, ""))
            t_pass = time.perf_counter() - t_epoch
            keys = sorted(sums)
            vec = D.all_reduce_mean(torch.stack([sums[k].to(dtype) for k in keys]) / nb, info)
            row: dict[str, float] = {"epoch": float(epoch + 1), "lr": lr}
            row.update({f"train_{k}": float(v) for k, v in zip(keys, vec, strict=True)})
            model.eval()
            validated = (epoch + 1) % config.val_every == 0 or epoch + 1 == config.epochs
            if validated:
                val, val_emb = validate(model, ep_val, initial_embeddings(model, ep_val.slots),
                                        config)
                row.update({f"val_{k}": v for k, v in val.items()})
            row["train_seconds"] = t_pass
            row["seconds"] = time.perf_counter() - t_epoch
            if validated and metric not in row:
                raise MadgError(f"early_stopping_metric {metric!r} is not a metric; "
                                f"choose from {', '.join(c for c in row if c.startswith('val_'))}")
            if validated and not math.isfinite(row[metric]):
                raise NonFiniteError(f"validation metric {metric} is not finite at epoch "
                                     f"{epoch + 1}; training stopped"
                                     + (f", the last good checkpoint is kept in {run_dir}"
                                        if run_dir is not None else ""))
            history.append(row)
            if validated and _improved(row[metric], best_value, config.min_delta):
                best_value, best_epoch, bad_epochs = row[metric], epoch + 1, 0
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                best_val_emb = val_emb
                if run_dir is not None and info.is_main:
                    save_checkpoint(run_dir / "best.pt", state(epoch + 1))
            elif validated:  # patience counts epochs (since the best), validated or not
                bad_epochs = epoch + 1 - best_epoch
            if run_dir is not None and info.is_main:
                save_checkpoint(run_dir / "last.pt", state(epoch + 1))
                write_metrics_csv(run_dir / METRICS_FILE, history)
            line = (f"epoch {epoch + 1}/{config.epochs} {row['seconds']:.1f}s | train "
                    f"{_short(row, 'train_')} | val {_short(row, 'val_')}")
            bar.update(epoch + 1, info=line.split("| ", 1)[1])
            if log is not None:
                log(line)
            stop = config.patience > 0 and bad_epochs >= config.patience
            if D.broadcast_flag(stop, info, device):
                stopped = "early_stopping"
                break
            D.barrier(info)
    finally:
        bar.stop()
    if best_state is not None:  # the best epoch's weights
        model.load_state_dict(best_state)
        val_emb = best_val_emb
    model.eval()
    if run_dir is not None and info.is_main:
        write_predictions(model, data, config, run_dir / PREDICTIONS_FILE)
    D.barrier(info)
    return TrainResult(model=model, config=config, spec=spec, history=history,
                       best_epoch=best_epoch, epochs=len(history), stopped=stopped,
                       run_dir=run_dir, seconds=time.perf_counter() - t_start,
                       val_embeddings=val_emb)


def best_epoch_path(run_dir: Path | None) -> Path:
    return Path(run_dir or ".") / "best.pt"


def write_predictions(model: MADGModel, data: Dataset, config: TrainConfig, path: Path,
                      adapt_steps: int = 100) -> None:
    """Fig. 5's data: for the first ``figure_episodes`` held-out episodes (the test
    split, else validation), the true states and the model's prediction from step k
    after fitting the embeddings on steps 0..k."""
    from madg.learn.adapt import adapt

    held = data.split_subset("test")
    split = "test"
    if held.num_episodes == 0:
        held, split = data.split_subset("val"), "val"
    k = config.val_observed
    if held.num_episodes == 0 or config.figure_episodes == 0 or k >= held.horizon:
        return
    sel = held.subset(torch.arange(min(config.figure_episodes, held.num_episodes)))
    res = adapt(model, sel, observed=k, steps=adapt_steps, lr=config.val_adapt_lr,
                loss=config.loss, terms=config.adapt_terms)
    out = {
        "states": res.states.cpu(), "predicted": res.predicted.cpu(),
        "predicted_mean_embedding": res.predicted_initial.cpu(), "observed": k,
        "split": split, "dt": float(data.dt),
    }
    atomic_write_bytes(path, lambda p: torch.save(out, p))
