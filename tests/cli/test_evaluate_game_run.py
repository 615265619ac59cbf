"""`madg evaluate` on a `madg train-game` run directory: the learned game is the model's
row (its embeddings fitted on the observed steps), beside the baselines asked for."""

from __future__ import annotations

import json
from pathlib import Path

from madg.cli.main import main
from madg.data.io import save
from madg.testing import goal_seeking

TINY = ["--epochs", "1", "--batch-size", "4", "--hidden", "8", "--embedding-dim", "2"]


def test_evaluate_scores_a_train_game_run(tmp_path: Path, capsys) -> None:
    path = save(goal_seeking(E=10, T=10, N=2, seed=0), tmp_path / "data.h5")
    run = tmp_path / "game"
    assert main(["train-game", str(path), "--out", str(run), "--no-progress", *TINY]) == 0
    capsys.readouterr()
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(run), str(path), "--observed", "4", "--split", "all",
                 "--methods", "madg", "learned_game", "constant_velocity", "--out",
                 str(out)]) == 0
    assert "not trained again" in capsys.readouterr().err
    rows = {r["method"]: r for r in json.loads(out.read_text())["results"]}
    # "madg" names a `madg train` run's model: for a game run the learned game stands
    # in, and "learned_game" is that same game (one row, not a second training)
    assert set(rows) == {"learned game", "constant_velocity"}
    assert len(json.loads(out.read_text())["results"]) == 2
    assert all(r["ade"] == r["ade"] and r["ade"] >= 0 for r in rows.values())
    # a directory that is neither kind of run still fails in one line
    assert main(["evaluate", str(tmp_path), str(path), "--observed", "4"]) == 1
    assert "checkpoint" in capsys.readouterr().err


def test_evaluate_says_how_many_prediction_solves_did_not_converge(tmp_path: Path, capsys,
                                                                   monkeypatch) -> None:
    import madg.cli.evaluate_commands as ec
    from madg.learn.game_checkpoint import load_game_model
    from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
    from madg.solve import SolverSettings

    path = save(goal_seeking(E=10, T=10, N=2, seed=0), tmp_path / "data.h5")
    run = tmp_path / "game"
    assert main(["train-game", str(path), "--out", str(run), "--no-progress", *TINY]) == 0
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(run), str(path), "--observed", "4", "--split", "all",
                 "--methods", "constant_velocity", "--out", str(out)]) == 0
    counts = json.loads(out.read_text())["learned_game_solves"]
    # the default solver converges
    assert counts == {"games": 10, "not_converged": 0, "nonfinite_embeddings": 0}
    assert "did not converge" not in capsys.readouterr().err
    # one iteration of the solver: no game converges, and the command says so
    capped = GamePredictorSettings(solver=SolverSettings(max_iterations=1, merit="max",
                                                         watchdog_after=0))
    monkeypatch.setattr(ec, "_game_predictor", lambda run_dir, data: GamePredictor(
        load_game_model(run_dir / "game_model.pt"), capped, data=data))
    assert main(["evaluate", str(run), str(path), "--observed", "4", "--split", "all",
                 "--methods", "constant_velocity", "--out", str(out), "--overwrite"]) == 0
    assert "10 of 10 prediction solves did not converge" in capsys.readouterr().err
    assert json.loads(out.read_text())["learned_game_solves"] == {
        "games": 10, "not_converged": 10, "nonfinite_embeddings": 0}
