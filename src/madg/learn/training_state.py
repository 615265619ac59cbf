"""In-memory snapshots of a game-cost training state (the cost networks, the dynamics,
the embeddings and the optimiser), from which :func:`madg.learn.game_train.train_game_cost`
replays an epoch that met a non-finite loss or parameters."""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn


def snapshot(net: nn.Module, dyn: object, emb: Tensor,
             opt: torch.optim.Optimizer) -> dict[str, object]:
    """Copies of the state of the networks, the dynamics (where a module), the
    embeddings and the optimiser."""
    return {
        "net": copy.deepcopy(net.state_dict()),
        "dyn": copy.deepcopy(dyn.state_dict()) if isinstance(dyn, nn.Module) else None,
        "emb": emb.detach().clone(),
        "opt": copy.deepcopy(opt.state_dict()),
    }


def restore(state: dict[str, object], net: nn.Module, dyn: object, emb: Tensor,
            opt: torch.optim.Optimizer) -> None:
    """Put a :func:`snapshot` back, in place."""
    net.load_state_dict(state["net"])  # type: ignore[arg-type]
    if isinstance(dyn, nn.Module):
        dyn.load_state_dict(state["dyn"])  # type: ignore[arg-type]
    with torch.no_grad():
        emb.copy_(state["emb"])  # type: ignore[arg-type]
    opt.load_state_dict(state["opt"])  # type: ignore[arg-type]
