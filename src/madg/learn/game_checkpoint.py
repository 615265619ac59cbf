"""A safe checkpoint of a trained learned game (:class:`madg.learn.game_train.GameModel`).

The file holds only what ``torch.load(weights_only=True)`` accepts: state dicts of the
cost networks, of a learned dynamics model and of the amortised embedding encoder (when
the model has one), the training embeddings, and the cost spec, the training settings
and the per-epoch metrics as plain dicts. Version 1 files (written before the encoder)
load with ``encoder=None``: the predictor then falls back to its candidate starts. Nothing is
unpickled as code, so loading a file from elsewhere runs nothing. It is written to a
temporary file in the same folder and renamed, so an interrupted save leaves the old
file (or none), never half a file.
"""

from __future__ import annotations

import os
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from madg.errors import DataError
from madg.game.dynamics import Dynamics, dynamics_by_name
from madg.learn.game_cost import GameCostNet, GameCostSpec
from madg.learn.game_dynamics import LearnedDynamics
from madg.learn.game_encoder import encoder_from_state, encoder_state
from madg.learn.game_train import EpochMetrics, GameModel, GameTrainSettings

FORMAT = "madg-game-model"
VERSION = 2
"""2: the optional embedding encoder (``"encoder"``: None or its config and state)."""


def game_model_state(model: GameModel) -> dict[str, Any]:
    """The checkpoint's contents: tensors, state dicts and plain dicts only."""
    dyn = model.dynamics
    learned = isinstance(dyn, LearnedDynamics)
    dyn_state = ({k: v.detach().cpu() for k, v in dyn.state_dict().items()}
                 if isinstance(dyn, LearnedDynamics) else None)
    return {
        "format": FORMAT,
        "version": VERSION,
        "cost_spec": model.cost.spec.to_dict(),
        "cost": {k: v.detach().cpu() for k, v in model.cost.state_dict().items()},
        "dynamics": {
            "name": model.dynamics_name,
            "learned": learned,
            "state_dim": int(dyn.state_dim),
            "control_dim": int(dyn.control_dim),
            "hidden": int(model.settings.dynamics_hidden),
            "control_affine": bool(getattr(dyn, "control_affine", False)),
            "control_basis": str(getattr(dyn, "control_basis", "orthonormal")),
            "state": dyn_state,
        },
        "dt": float(model.dt),
        "embeddings": model.embeddings.detach().cpu(),
        "settings": asdict(model.settings),
        "history": [asdict(h) for h in model.history],
        "encoder": None if model.encoder is None else encoder_state(model.encoder),
        "control_noise_std": float(model.control_noise_std),
    }


def save_game_model(model: GameModel, path: Path) -> Path:
    """Write ``model`` to ``path`` atomically (temporary file beside it, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(game_model_state(model), tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _dataclass_from(cls: type, values: dict[str, Any]) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise DataError(f"{cls.__name__}: unknown fields {', '.join(unknown)} in the checkpoint")
    return cls(**values)


def load_game_model(path: Path, device: str | torch.device = "cpu") -> GameModel:
    """Read a checkpoint written by :func:`save_game_model` (``weights_only=True``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no game-model checkpoint {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # a truncated or foreign file: one line, not a traceback
        raise DataError(f"cannot read the game-model checkpoint {path}: {e}") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise DataError(f"{path} is not a madg game-model checkpoint")
    if int(state.get("version", 0)) > VERSION:
        raise DataError(f"{path}: checkpoint version {state['version']} is newer than "
                        f"this madg reads ({VERSION})")
    spec_d = dict(state["cost_spec"])
    spec_d["position"] = tuple(spec_d["position"])
    spec = _dataclass_from(GameCostSpec, spec_d)
    net = GameCostNet(spec).to(device)
    net.load_state_dict(state["cost"])
    net = net.to(state["cost"]["state_mean"].dtype)
    d = state["dynamics"]
    dt = float(state["dt"])
    dyn: Dynamics
    if d["learned"]:
        ld = LearnedDynamics(int(d["state_dim"]), int(d["control_dim"]), dt, int(d["hidden"]),
                             bool(d.get("control_affine", False)),  # absent: the earlier net
                             str(d.get("control_basis", "unit")))  # absent: unit columns
        ld.load_state_dict(d["state"])
        dyn = ld.to(device).to(d["state"]["x_mean"].dtype)
    else:
        dyn = dynamics_by_name(d["name"], dt)
    settings_d = dict(state["settings"])
    settings = _dataclass_from(GameTrainSettings, settings_d)
    history = [_dataclass_from(EpochMetrics, dict(h)) for h in state["history"]]
    enc_state = state.get("encoder")  # absent in version 1
    encoder = None if enc_state is None else encoder_from_state(enc_state).to(device)
    return GameModel(cost=net, dynamics=dyn, dynamics_name=str(d["name"]), dt=dt,
                     embeddings=state["embeddings"], settings=settings, history=history,
                     encoder=encoder,
                     control_noise_std=float(state.get("control_noise_std", 0.0)))
