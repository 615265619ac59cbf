"""Figures of a training run: the paper's Fig. 4 (each loss term and the total per
epoch, train and validation) and Fig. 5 (predicted against true trajectories of
held-out episodes). Matplotlib with the Agg backend; files are written atomically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from madg.errors import DataError  # noqa: E402
from madg.plotting._save import save_figure  # noqa: E402

LOSS_FIGURE = "fig4_losses.png"
PREDICTION_FIGURE = "fig5_predictions.png"

_PANELS = (
    ("total", "total (weighted sum)"),
    ("dynamics", "dynamics"),
    ("acceleration", "acceleration"),
    ("embedding", "embedding"),
    ("ece", "ECE cost term"),
    ("entropy", "ECE entropy term"),
    ("correction", "ECE Laplace correction"),
    ("ade", "rollout error (val ADE)"),
)


def plot_losses(history: Sequence[dict[str, float]], path: Path, title: str = "") -> Path:
    """Fig. 4: one panel per loss term (and the total, and the validation rollout
    error), train and validation against the epoch. A panel whose values are all
    positive uses a log scale."""
    if not history:
        raise DataError("no epochs to plot (empty metrics)")
    epochs = [r["epoch"] for r in history]
    # Validation columns may be absent from some epochs (TrainConfig.val_every).
    present = {c for r in history for c in r}
    panels = [(k, lab) for k, lab in _PANELS
              if f"train_{k}" in present or f"val_{k}" in present]
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False)
    for ax, (key, label) in zip(axes.flat, panels, strict=False):
        positive = True
        for split, style in (("train", "-"), ("val", "--")):
            col = f"{split}_{key}"
            if col not in present:
                continue
            kept = [(e, r[col]) for e, r in zip(epochs, history, strict=True)
                    if not math.isnan(r.get(col, math.nan))]  # (a CSV's blanks read as NaN)
            xs, ys = [e for e, _ in kept], [y for _, y in kept]
            positive &= all(y > 0 for y in ys if math.isfinite(y))
            ax.plot(xs, ys, style, label=split, lw=1.5)
        if positive:
            ax.set_yscale("log")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(title or "Loss terms per epoch (Fig. 4)", fontsize=12)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_predictions(pred: dict[str, Any], path: Path, title: str = "") -> Path:
    """Fig. 5: for each held-out episode, every agent's true path (solid), the observed
    first k steps (thick), the model's prediction from step k after fitting the
    embeddings on them (dashed) and with the mean embedding (dotted)."""
    for key in ("states", "predicted", "observed"):
        if key not in pred:
            raise DataError(f"predictions lack {key!r}")
    states, predicted = pred["states"], pred["predicted"]
    mean_pred = pred.get("predicted_mean_embedding")
    k = int(pred["observed"])
    E, _, N, _ = states.shape
    cols = min(E, 4)
    rows = math.ceil(E / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.8 * cols, 3.6 * rows), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for e, ax in enumerate(axes.flat):
        if e >= E:
            ax.axis("off")
            continue
        for i in range(N):
            c = colors[i % len(colors)]
            s, p = states[e, :, i], predicted[e, :, i]
            ax.plot(s[:, 0], s[:, 1], "-", color=c, lw=1.2, label="true" if i == 0 else None)
            ax.plot(s[: k + 1, 0], s[: k + 1, 1], "-", color=c, lw=3.0, alpha=0.5,
                    label=f"observed (k={k})" if i == 0 else None)
            ax.plot(p[k:, 0], p[k:, 1], "--", color=c, lw=1.5,
                    label="predicted" if i == 0 else None)
            if mean_pred is not None:
                q = mean_pred[e, :, i]
                ax.plot(q[k:, 0], q[k:, 1], ":", color=c, lw=1.2,
                        label="mean embedding" if i == 0 else None)
            ax.plot(s[0, 0], s[0, 1], "o", color=c, ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{pred.get('split', 'held-out')} episode {e}", fontsize=10)
        ax.grid(alpha=0.3)
        if e == 0:
            ax.legend(fontsize=7, loc="best")
    fig.suptitle(title or "Predicted against true trajectories (Fig. 5)", fontsize=12)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_run(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Write Fig. 4 (from metrics.csv) and Fig. 5 (from predictions.pt, if present)
    of a run directory into ``out_dir`` (default the run directory)."""
    from madg.learn.train import METRICS_FILE, PREDICTIONS_FILE, read_metrics_csv

    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir
    # Checked before the output folder is made (a missing run directory was created,
    # a file gave "[Errno 17] File exists").
    if not run_dir.exists():
        raise FileNotFoundError(f"no run directory {run_dir}")
    if not run_dir.is_dir():
        raise DataError(f"{run_dir} is a file, not a training run directory")
    metrics = run_dir / METRICS_FILE
    if not metrics.exists():
        raise FileNotFoundError(f"{run_dir} has no {METRICS_FILE} (is it a training run?)")
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    try:
        history = read_metrics_csv(metrics)
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"cannot read {metrics}: {e}") from e
    written = [plot_losses(history, out / LOSS_FIGURE, f"Loss terms per epoch: {run_dir.name}")]
    preds = run_dir / PREDICTIONS_FILE
    if preds.exists():
        try:
            data = torch.load(preds, map_location="cpu", weights_only=True)
        except Exception as e:
            raise DataError(f"corrupt {preds}: {type(e).__name__}: {e}") from e
        written.append(plot_predictions(data, out / PREDICTION_FIGURE,
                                        f"Predicted vs true trajectories: {run_dir.name}"))
    return written
