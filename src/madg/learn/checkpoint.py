"""Checkpoints and run directories.

A checkpoint is one ``torch.save`` file (loaded with ``weights_only=True``: plain
containers and tensors only) holding the model's weights and normalisation statistics,
the optimiser state, the training settings, the model spec, the data fingerprint, the
validation embeddings, the early-stopping state and the metric history, so ``--resume``
continues exactly where the run stopped.

A run directory holds settings.json, metrics.csv, last.pt (every epoch), best.pt (the
best validation epoch), predictions.pt (Fig. 5's data) and the figures.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import Dataset
from madg.errors import DataError
from madg.learn.config import TrainConfig
from madg.learn.model import STAT_NAMES, MADGModel, ModelSpec

FORMAT = "madg-learn-checkpoint"
VERSION = 1
REQUIRED = ("format", "version", "config", "spec", "model", "epoch")
METRICS_FILE = "metrics.csv"


def atomic_write_bytes(path: Path, write: Any) -> None:
    """Call ``write(tmp_path)`` then rename tmp_path onto ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def finite_json(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None (JSON has no NaN; a bare
    ``NaN`` makes the file unreadable to strict parsers)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_json(v) for v in obj]
    return obj


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as strict JSON (non-finite floats as null), atomically."""
    text = json.dumps(finite_json(obj), indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(path, lambda p: Path(p).write_text(text))


def write_metrics_csv(path: Path, history: list[dict[str, float]]) -> None:
    """Write the per-epoch history as metrics.csv (atomically; columns in first-seen order)."""
    if not history:
        return
    cols: list[str] = []
    for row in history:
        cols += [c for c in row if c not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for row in history:
        w.writerow({c: row.get(c, "") for c in cols})
    text = buf.getvalue()
    atomic_write_bytes(path, lambda p: Path(p).write_text(text))


def read_metrics_csv(path: Path) -> list[dict[str, float]]:
    """The rows of a run's metrics.csv as floats."""
    with open(path, newline="") as f:
        return [{k: float(v) if v != "" else math.nan for k, v in row.items()}
                for row in csv.DictReader(f)]


def save_checkpoint(path: Path, state: Mapping[str, Any]) -> None:
    """Write a checkpoint atomically (a crash never leaves a half-written file)."""
    full = {"format": FORMAT, "version": VERSION, **state}
    atomic_write_bytes(path, lambda p: torch.save(full, p))


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and validate a checkpoint; DataError if it is corrupt or not one."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated, garbage, foreign pickle...
        raise DataError(f"corrupt checkpoint {path}: {type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise DataError(f"{path} is not a madg learn checkpoint")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise DataError(f"corrupt checkpoint {path}: missing {', '.join(missing)}")
    if ckpt["version"] != VERSION:
        raise DataError(f"checkpoint {path} has format version {ckpt['version']}, "
                        f"this madg reads {VERSION}")
    return ckpt


def model_from_checkpoint(ckpt: Mapping[str, Any], path: Path | str = "checkpoint") -> MADGModel:
    """Rebuild the model of a checkpoint (on the CPU, in the checkpoint's dtype)."""
    try:
        config = TrainConfig.from_dict(ckpt["config"])
        spec = ModelSpec.from_dict(ckpt["spec"])
        state = ckpt["model"]
        stats = {k: state[k] for k in STAT_NAMES}
        dtype = torch.float64 if config.dtype == "float64" else torch.float32
        with _default_dtype(dtype):
            model = MADGModel(config.model, spec, stats)
        model.load_state_dict(state)
    except DataError:
        raise
    except Exception as e:
        raise DataError(f"corrupt checkpoint {path}: cannot rebuild the model "
                        f"({type(e).__name__}: {e})") from e
    return model.to(dtype)


class _default_dtype:
    def __init__(self, dtype: torch.dtype) -> None:
        self.dtype = dtype

    def __enter__(self) -> None:
        self.old = torch.get_default_dtype()
        torch.set_default_dtype(self.dtype)

    def __exit__(self, *exc: object) -> None:
        torch.set_default_dtype(self.old)


@dataclass(frozen=True)
class Run:
    """A trained run loaded from its directory."""

    model: MADGModel
    config: TrainConfig
    spec: ModelSpec
    checkpoint: dict[str, Any]
    path: Path


def load_run(run_dir: Path, which: str = "best", fallback: bool = True) -> Run:
    """The model of a run directory: ``which`` = "best" (best.pt; else last.pt when
    ``fallback``, else FileNotFoundError) or "last"."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run directory {run_dir}")
    names = ["best.pt", "last.pt"] if which == "best" and fallback else [f"{which}.pt"]
    for name in names:
        if (run_dir / name).exists():
            path = run_dir / name
            break
    else:
        raise FileNotFoundError(f"{run_dir} holds no checkpoint ({' or '.join(names)})")
    ckpt = load_checkpoint(path)
    model = model_from_checkpoint(ckpt, path)
    model.eval()
    return Run(model=model, config=TrainConfig.from_dict(ckpt["config"]),
               spec=ModelSpec.from_dict(ckpt["spec"]), checkpoint=ckpt, path=path)


# ---- what a resumed run checks ---------------------------------------------------------


def data_fingerprint(data: Dataset) -> dict[str, Any]:
    """What a resumed run checks the data against."""
    return {
        "episodes": data.num_episodes,
        "train_episodes": int((data.split == 0).sum()),
        "horizon": data.horizon,
        "agents": data.num_agents,
        "state_dim": data.state_dim,
        "control_dim": data.control_dim,
        "dt": float(data.dt),
        "dynamics": data.dynamics,
        "scenario": data.scenario,
        "sha256": data_hash(data),
    }


def data_hash(data: Dataset) -> str:
    """SHA-256 of the data's arrays (states, controls, split) as float64/int64 bytes: a
    content hash, unlike a float sum, the same whatever the thread count."""
    h = hashlib.sha256()
    for t in (data.states, data.controls, data.split):
        if t is None:
            h.update(b"none")
            continue
        a = t.detach().cpu()
        a = a.to(torch.float64) if a.is_floating_point() else a.to(torch.int64)
        h.update(str(tuple(a.shape)).encode())
        h.update(a.contiguous().numpy().tobytes())
    return h.hexdigest()


def same_data(stored: Any, data: Dataset) -> bool:
    """Whether ``data`` is the data of a checkpoint's fingerprint ``stored``; runs
    written before the content hash stored a float sum of the states, compared with a
    relative tolerance (the sum depends on the thread count in its last digits)."""
    now = data_fingerprint(data)
    if not isinstance(stored, dict):
        return False
    if "sha256" in stored:
        return bool(stored == now)
    old = {k: v for k, v in stored.items() if k != "checksum"}
    if old != {k: v for k, v in now.items() if k != "sha256"} or "checksum" not in stored:
        return False
    total = float(data.states.double().sum())
    return math.isclose(float(stored["checksum"]), total, rel_tol=1e-12, abs_tol=1e-12)


def check_run_dir(run_dir: Path) -> None:
    """Refuse a run directory that is a file or a folder with contents (a new run)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"--out {run_dir} is a file, not a run directory; give a "
                              "new folder")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"run directory {run_dir} exists and is not empty "
                              "(use --resume to continue it, or another --out)")
