"""Smoke runs of ``madg train-game`` and ``madg plot game`` on tiny budgets, and the
game-model checkpoint (weights_only, atomic, same predictions after a round trip)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest
import torch

from madg.cli.main import main
from madg.data.io import save
from madg.errors import DataError
from madg.learn.game_checkpoint import load_game_model, save_game_model
from madg.learn.game_train import GameTrainSettings, train_game_cost
from madg.testing import goal_seeking

TINY = ["--epochs", "2", "--batch-size", "4", "--hidden", "8", "--embedding-dim", "2"]


def _data(tmp: Path, name: str, **kw: object) -> Path:
    ds = goal_seeking(E=10, T=10, N=2, seed=0, **kw)  # type: ignore[arg-type]
    return save(ds, tmp / name)


def test_train_game_on_state_only_data_with_known_dynamics(tmp_path: Path, capsys) -> None:
    path = _data(tmp_path, "states.h5", controls=False)
    run = tmp_path / "run"
    assert main(["train-game", str(path), "--out", str(run), *TINY]) == 0
    out = capsys.readouterr().out
    assert "train-game: 2/2" in out  # one progress line per epoch off a terminal
    settings = json.loads((run / "settings.json").read_text())["settings"]["train"]
    assert settings["dynamics"] == "known" and settings["control_dim"] == 2
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    assert all(torch.isfinite(torch.tensor(float(r["nll"]))) for r in rows)
    model = load_game_model(run / "game_model.pt")
    assert not model.learned_dynamics and len(model.history) == 2
    # a second run into the same folder needs --overwrite (one-line error otherwise)
    assert main(["train-game", str(path), "--out", str(run), *TINY]) == 1
    assert "--overwrite" in capsys.readouterr().err
    # and a control size that contradicts the known dynamics is refused
    assert main(["train-game", str(path), "--out", str(tmp_path / "r2"), "--control-dim",
                 "3", *TINY]) == 1
    assert "contradicts" in capsys.readouterr().err


def test_train_game_on_unknown_dynamics_learns_latent_controls(tmp_path: Path, capsys) -> None:
    ds = dataclasses.replace(goal_seeking(E=10, T=10, N=2, seed=1), controls=None,
                             dynamics="unknown")
    path = save(ds, tmp_path / "unknown.h5")
    run = tmp_path / "run"
    assert main(["train-game", str(path), "--out", str(run), "--control-dim", "3", *TINY]) == 0
    settings = json.loads((run / "settings.json").read_text())["settings"]["train"]
    assert settings["dynamics"] == "learned" and settings["control_dim"] == 3
    model = load_game_model(run / "game_model.pt")
    assert model.learned_dynamics and model.control_dim == 3
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 2 and all(float(r["dynamics"]) == float(r["dynamics"]) for r in rows)
    png = tmp_path / "cost.png"
    assert main(["plot", "game", str(run), str(path), "--episode", "9", "--step", "3",
                 "--out", str(png), "--resolution", "20"]) == 0
    assert png.stat().st_size > 1000


def test_checkpoint_round_trip_is_weights_only_and_atomic(tmp_path: Path) -> None:
    data = goal_seeking(E=8, T=8, N=2, seed=2)
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=4, hidden=8,
                                                    embedding_dim=2))
    path = save_game_model(model, tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)  # plain containers and tensors only
    assert isinstance(raw["settings"], dict) and isinstance(raw["cost_spec"], dict)
    assert not list(tmp_path.glob(".m.pt.tmp*"))  # no temporary left behind
    back = load_game_model(path)
    x = data.states[:2, 0].float()
    e = model.embeddings[:2]
    u = x.new_zeros(2, 2, 2)
    torch.testing.assert_close(back.cost.value(x, u, e), model.cost.value(x, u, e))
    torch.testing.assert_close(back.embeddings, model.embeddings)
    assert back.settings == model.settings and back.history == model.history
    # negative control: a file that is not a checkpoint is refused in one line
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="cannot read"):
        load_game_model(tmp_path / "bad.pt")
