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
from madg.errors import DataError, InvalidValueError
from madg.learn.game_checkpoint import load_game_model, save_game_model
from madg.learn.game_train import GameTrainSettings, train_game_cost
from madg.testing import goal_seeking

# One initialisation (the default keeps the better of 2 on val: tested below).
TINY = ["--epochs", "2", "--batch-size", "4", "--hidden", "8", "--embedding-dim", "2",
        "--restarts", "1"]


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
    assert settings["anchored"] is False
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    assert all(torch.isfinite(torch.tensor(float(r["nll"]))) for r in rows)
    model = load_game_model(run / "game_model.pt")
    assert not model.learned_dynamics and len(model.history) == 2
    assert model.encoder is not None  # trained by default, its held-out errors beside it
    enc = json.loads((run / "encoder.json").read_text())
    assert enc["holdout_mse"] >= 0 and enc["mean_embedding_mse"] >= 0
    assert "held-out embedding mse" in out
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
    written = json.loads((run / "settings.json").read_text())
    settings = written["settings"]["train"]
    assert settings["dynamics"] == "learned" and settings["control_dim"] == 3
    model = load_game_model(run / "game_model.pt")
    assert model.learned_dynamics and model.control_dim == 3
    out = capsys.readouterr().out
    # latent controls: both gauges trained, the physics one plain and anchored; the one
    # of lower val ADE kept and said
    assert settings["anchored"] == "auto"
    sel = written["candidate_selection"]
    ades = sel["val_ade"]
    assert set(ades) == {"physics", "physics, anchored", "innovation"}
    assert all(v == v for v in ades.values())
    assert sel["chosen"] == min(ades, key=ades.get)
    assert sel["latent_gauge"] == model.settings.latent_gauge
    assert sel["anchored"] == model.cost.spec.anchored == ("anchored" in sel["chosen"])
    assert model.settings.anchored is model.cost.spec.anchored  # the kept one, resolved
    basis = {"physics": "orthonormal", "innovation": "innovation"}[sel["chosen"]]
    assert model.dynamics.control_basis == basis  # type: ignore[attr-defined]
    assert "kept: " in out
    assert main(["train-game", str(path), "--out", str(tmp_path / "plain"), "--no-encoder",
                 "--control-dim", "3", "--latent-gauge", "innovation", "--anchored", "False",
                 *TINY]) == 0
    plain = tmp_path / "plain"
    fixed = load_game_model(plain / "game_model.pt")
    assert fixed.encoder is None and fixed.settings.latent_gauge == "innovation"
    assert "candidate_selection" not in json.loads((plain / "settings.json").read_text())
    assert not (plain / "encoder.json").exists()
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 2 and all(float(r["dynamics"]) == float(r["dynamics"]) for r in rows)
    png = tmp_path / "cost.png"
    assert main(["plot", "game", str(run), str(path), "--episode", "9", "--step", "3",
                 "--out", str(png), "--resolution", "20"]) == 0
    assert png.stat().st_size > 1000


def test_plot_game_checks_its_output_first(tmp_path: Path, capsys) -> None:
    """An --out without an image suffix (or with .h5) was a ValueError traceback from
    savefig; a missing folder an [Errno 2] on the temporary name; --margin < 0 ran."""
    path = _data(tmp_path, "d.h5")
    run = tmp_path / "run"
    assert main(["train-game", str(path), "--out", str(run), "--no-encoder", "--no-progress",
                 *TINY[2:], "--epochs", "1"]) == 0
    capsys.readouterr()
    before = sorted(p.name for p in tmp_path.iterdir())
    for out, extra, needle in [("cost", [], "name an image file"),
                               ("d.h5", [], "name an image file"),
                               ("nodir/c.png", [], "does not exist"),
                               ("c.png", ["--margin", "-1"], "--margin")]:
        rc = main(["plot", "game", str(run), str(path), "--out", str(tmp_path / out),
                   "--resolution", "5", *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and needle in err[0], (out, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert main(["plot", "game", str(run), str(path), "--out", str(tmp_path / "c.PDF"),
                 "--resolution", "5"]) == 0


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


def test_cost_grid_is_the_learned_cost_with_the_agent_moved() -> None:
    """The heat map's values are the network's cost of the joint state with only the
    drawn agent's position changed (an independent evaluation at one grid point)."""
    from madg.plotting.game import cost_grids

    data = goal_seeking(E=8, T=8, N=3, seed=3)
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=4, hidden=8,
                                                    embedding_dim=2))
    gx, gy, learned, true = cost_grids(model, data, episode=0, step=2, agent=1,
                                       resolution=9)
    assert true is None  # the goal-seeking builder's game is not a scenario's
    assert float(learned.min()) == 0.0 and learned.shape == (9, 9)
    x = data.states[0, 2].clone().float().unsqueeze(0).repeat(2, 1, 1)
    x[0, 1, :2] = torch.stack([gx[6], gy[3]]).float()  # column 6, row 3
    x[1, 1, :2] = torch.stack([gx[0], gy[0]]).float()
    e = model.embeddings[0].unsqueeze(0).expand(2, 3, -1)
    with torch.no_grad():
        c = model.cost.value(x, x.new_zeros(2, 3, 2), e)[:, 1].double()
    torch.testing.assert_close(learned[3, 6] - learned[0, 0], c[0] - c[1], rtol=1e-4,
                               atol=1e-5)
    # negative control: rows are y, columns x (the transposed point differs)
    assert abs(float(learned[6, 3] - learned[3, 6])) > 1e-6


def test_plot_game_draws_the_true_crossing_cost_beside_the_learned(tmp_path: Path) -> None:
    """On crossing data the true panel is the scenario's cost with the episode's
    private parameters: over the grid it is lowest near the drawn agent's goal."""
    from madg.data.io import load
    from madg.plotting.game import cost_grids

    path = tmp_path / "crossing.h5"
    assert main(["generate", "--scenario", "crossing", "--episodes", "5", "--seed", "0",
                 "--horizon", "20", "--out", str(path)]) == 0
    data = load(path)
    run = tmp_path / "run"
    assert main(["train-game", str(path), "--out", str(run), "--epochs", "1",
                 "--hidden", "8", "--embedding-dim", "2"]) == 0
    model = load_game_model(run / "game_model.pt")
    gx, gy, _, true = cost_grids(model, data, episode=0, step=0, agent=0, resolution=41,
                                 margin=3.0)
    assert true is not None
    row, col = divmod(int(true.argmin()), 41)
    goal = data.params["goal"][0, 0]
    spacing = float(gx[1] - gx[0]) + float(gy[1] - gy[0])
    assert abs(float(gx[col] - goal[0])) + abs(float(gy[row] - goal[1])) < 1.0 + spacing
    png = tmp_path / "cost.png"
    assert main(["plot", "game", str(run), str(path), "--out", str(png)]) == 0
    assert png.stat().st_size > 1000


def test_restarts_train_independent_initialisations_and_keep_the_lowest_val_ade() -> None:
    """Known dynamics (no gauge to choose) with restarts 2: two seeds trained, each
    scored on val, the lower kept; restart 0 is the plain training of the same seed."""
    from madg.learn.game_select import restart_seed, train_game_model

    data = goal_seeking(E=12, T=10, N=2, seed=4)
    s = GameTrainSettings(epochs=1, batch_size=4, hidden=8, embedding_dim=2, restarts=2,
                          restart_choice="val_ade")
    model, enc, sel = train_game_model(data, s, observed=4)
    assert enc is None and sel is not None
    assert set(sel.val_ade) == {"restart 0", "restart 1"}
    assert sel.chosen == min(sel.val_ade, key=sel.val_ade.get)  # type: ignore[arg-type]
    assert model.settings.seed == restart_seed(0, sel.restart)
    plain = train_game_cost(data, dataclasses.replace(s, restarts=1,
                                                      seed=restart_seed(0, sel.restart)))
    torch.testing.assert_close(model.embeddings, plain.embeddings)
    one, _, none = train_game_model(data, dataclasses.replace(s, restarts=1), observed=4)
    assert none is None and one.settings.seed == 0


def test_restarts_by_training_nll_keep_the_lowest_and_train_one_encoder() -> None:
    """restart_choice="nll" (the default): both restarts' costs trained, the one of lower
    final training NLL kept (the plain training of its seed, bit for bit), and only its
    encoder trained; the other's NLL is reported as dropped."""
    from madg.learn.game_encoder import EncoderSettings
    from madg.learn.game_select import final_nll, restart_seed, train_game_model

    data = goal_seeking(E=24, T=10, N=2, seed=4)
    s = GameTrainSettings(epochs=3, batch_size=4, hidden=8, embedding_dim=2, restarts=2)
    assert s.restart_choice == "nll"
    plain = [train_game_cost(data, dataclasses.replace(s, seed=restart_seed(0, r)))
             for r in range(2)]
    nlls = [final_nll(m) for m in plain]
    assert nlls[0] != nlls[1]
    best = int(nlls[1] < nlls[0])
    logs: list[str] = []
    enc = EncoderSettings(hidden=8, min_observed=3, max_observed=6, epochs=3,
                          likelihood_epochs=0)
    model, res, sel = train_game_model(data, s, enc, observed=4, log=logs.append)
    assert sel is not None and res is not None and model.encoder is res.encoder
    assert sel.chosen == f"restart {best}" and sel.restart == best
    assert set(sel.val_ade) == {"restart 0", "restart 1"}
    assert all(v is None for v in sel.val_ade.values())  # nothing scored on val
    assert "training NLL" in sel.reason and f"restart {1 - best}" in sel.reason
    torch.testing.assert_close(model.embeddings, plain[best].embeddings, rtol=0, atol=0)
    assert sum("encoder" in line and "held-out" in line for line in logs) >= 1
    assert not any(line.startswith("candidate") and "val ADE" in line for line in logs)
    # the median of the last three epochs: one epoch's spike does not decide
    spiky = dataclasses.replace(plain[0], history=[
        dataclasses.replace(plain[0].history[-1], nll=v) for v in (0.5, 9.0, 0.6)])
    assert final_nll(spiky) == 0.6


def test_restarts_chosen_early_train_on_to_the_numbers_of_one_run_through() -> None:
    """restart_epochs=2 of 5: both restarts train 2 epochs in turns, the one of lower
    NLL at epoch 2 (median of its epochs 1-2) trains on; it ends bit for bit as the
    plain 5-epoch training of its seed (pausing a training changes nothing), and the
    other stops at 2 epochs. Negative control: the rule at epoch 2 is not the final one
    on these seeds, so a choice made at the end would differ."""
    from madg.learn.game_select import (
        final_nll,
        restart_seed,
        train_game_model,
        training_epochs,
    )
    from madg.learn.game_train import game_training

    data = goal_seeking(E=24, T=10, N=2, seed=6)
    s = GameTrainSettings(epochs=5, batch_size=4, hidden=8, embedding_dim=2, restarts=2,
                          restart_epochs=2, lr=1e-2)
    plain = [train_game_cost(data, dataclasses.replace(s, seed=restart_seed(0, r)))
             for r in range(2)]
    early = [final_nll(m, 2) for m in plain]
    best = int(early[1] < early[0])
    assert best != int(final_nll(plain[1]) < final_nll(plain[0]))  # the negative control
    logs: list[str] = []
    epochs: list[int] = []
    model, _, sel = train_game_model(data, s, None, observed=4, log=logs.append,
                                     on_epoch=lambda m: epochs.append(m.epoch))
    assert sel is not None and sel.restart == best and "at epoch 2" in sel.reason
    # 2 + 2 epochs in turns, then the kept one's 3 more (a progress bar's total)
    assert epochs == [0, 1, 0, 1, 2, 3, 4] and training_epochs(data, s) == 7
    assert len(model.history) == 5 and model.settings.seed == restart_seed(0, best)
    torch.testing.assert_close(model.embeddings, plain[best].embeddings, rtol=0, atol=0)
    for p, q in zip(model.cost.state_dict().values(), plain[best].cost.state_dict().values(),
                    strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert [h.nll for h in model.history] == [h.nll for h in plain[best].history]
    assert any("training for 2 of 5 epochs" in line for line in logs)
    # two trainings advanced in turns give each its own numbers
    a, b = (game_training(data, dataclasses.replace(s, seed=restart_seed(0, r)))
            for r in range(2))
    for _ in range(5):
        ma, mb = next(a), next(b)
    assert [h.nll for h in ma.history] == [h.nll for h in plain[0].history]
    assert [h.nll for h in mb.history] == [h.nll for h in plain[1].history]
    with pytest.raises(InvalidValueError, match="restart_epochs"):
        GameTrainSettings(restart_epochs=0)


def test_train_game_keeps_the_better_of_two_initialisations_by_default(tmp_path: Path,
                                                                       capsys) -> None:
    path = _data(tmp_path, "data.h5")
    run = tmp_path / "run"
    tiny = [a for a in TINY if a not in ("--restarts", "1")]
    assert main(["train-game", str(path), "--out", str(run), "--no-progress", *tiny]) == 0
    out = capsys.readouterr().out
    assert "candidate restart 1: training NLL" in out and "kept: training NLL" in out
    settings = json.loads((run / "settings.json").read_text())["settings"]["train"]
    assert settings["restarts"] == 2 and settings["restart_choice"] == "nll"


def test_candidates_are_scored_with_regression_encoders_and_only_the_kept_one_fine_tuned(
) -> None:
    """finetune="chosen" (the default): the candidates' val ADEs are those of their
    regression encoders (= "all" with no fine-tuning), and the kept candidate's encoder
    is the one "all" gives it."""
    from madg.learn.game_encoder import EncoderSettings
    from madg.learn.game_select import train_game_model

    data = goal_seeking(E=24, T=10, N=2, seed=4)
    s = GameTrainSettings(epochs=1, batch_size=4, hidden=8, embedding_dim=2, restarts=2,
                          restart_choice="val_ade")
    enc = EncoderSettings(hidden=8, min_observed=3, max_observed=6, epochs=5,
                          likelihood_epochs=2, likelihood_batch=8)
    model, res, sel = train_game_model(data, s, enc, observed=4)
    _, _, regression = train_game_model(
        data, s, dataclasses.replace(enc, likelihood_epochs=0), observed=4)
    assert sel is not None and regression is not None
    assert sel.val_ade == regression.val_ade and sel.chosen == regression.chosen
    assert res is not None and res.pending is None and res.metrics.likelihood_epochs == 2
    assert model.encoder is res.encoder
    every, res_all, sel_all = train_game_model(data, s, enc, observed=4, finetune="all")
    assert sel_all is not None and res_all is not None
    assert sel_all.chosen == sel.chosen  # on this data both keep restart 0 ...
    assert sel_all.val_ade != sel.val_ade  # ... scored with fine-tuned encoders there
    for a, b in zip(res.encoder.state_dict().values(),  # the same encoder
                    res_all.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    torch.testing.assert_close(model.embeddings, every.embeddings, rtol=0, atol=0)
