"""Smoke runs of the learning commands: madg train, madg adapt, madg plot run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from madg.cli.main import main

io = pytest.importorskip("madg.data.io")


@pytest.fixture(scope="module")
def data_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from madg.testing import goal_seeking

    path = tmp_path_factory.mktemp("data") / "goals.h5"
    io.save(goal_seeking(E=12, T=8), path)
    return path


def test_train_adapt_plot_commands(data_file: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"model": {"embedding_dim": 2}, "val_observed": 3}))
    assert main(["train", str(data_file), "--out", str(run), "--preset", "quick",
                 "--epochs", "2", "--config", str(cfg), "--dynamics", "known",
                 "--no-progress", "--threads", "1"]) == 0
    for name in ("settings.json", "metrics.csv", "last.pt", "best.pt", "predictions.pt",
                 "fig4_losses.png", "fig5_predictions.png"):
        assert (run / name).exists(), name
    settings = json.loads((run / "settings.json").read_text())
    assert settings["train"]["model"]["embedding_dim"] == 2
    assert settings["train"]["model"]["dynamics"] == "known"
    assert settings["train"]["epochs"] == 2
    assert settings["command"]["data"] == str(data_file)
    out = capsys.readouterr().out
    assert "trained 2 epochs" in out
    # resume continues the run with its own settings (nothing left to do here)
    assert main(["train", str(data_file), "--out", str(run), "--resume", "--no-progress"]) == 0
    assert main(["train", str(data_file), "--out", str(run), "--resume", "--epochs", "5"]) == 1
    assert "--resume continues the run" in capsys.readouterr().err
    # a flag that repeats the run's own setting changes nothing and is accepted; a
    # config file or another preset is not
    assert main(["train", str(data_file), "--out", str(run), "--resume", "--epochs", "2",
                 "--dynamics", "known", "--no-progress", "--no-figures"]) == 0
    assert main(["train", str(data_file), "--out", str(run), "--resume", "--config",
                 str(cfg)]) == 1
    assert "drop --config" in capsys.readouterr().err
    # an existing run is not overwritten
    assert main(["train", str(data_file), "--out", str(run), "--no-progress"]) == 1
    assert "exists" in capsys.readouterr().err

    adapt_dir = tmp_path / "adapt"
    assert main(["adapt", str(run), str(data_file), "--out", str(adapt_dir), "--observed", "3",
                 "--steps", "5"]) == 0
    res = json.loads((adapt_dir / "adapt.json").read_text())
    assert res["fitted"]["ade"] > 0 and res["mean_embedding"]["ade"] > 0
    saved = torch.load(adapt_dir / "adapt.pt", weights_only=True)
    assert saved["embeddings"].shape[-1] == 2
    assert (adapt_dir / "fig5_predictions.png").exists()

    figs = tmp_path / "figs"
    assert main(["plot", "run", str(run), "--out", str(figs)]) == 0
    assert (figs / "fig4_losses.png").exists() and (figs / "fig5_predictions.png").exists()

    # madg evaluate: the run on its own data, then on data it does not belong to and
    # with a k longer than the episodes.
    ev = tmp_path / "ev.json"
    assert main(["evaluate", str(run), str(data_file), "--observed", "3", "--adapt-steps",
                 "3", "--out", str(ev), "--methods", "madg", "cv_least_squares",
                 "constant_velocity"]) == 0
    written = json.loads(ev.read_text())
    assert [r["method"] for r in written["results"]] == ["madg", "cv_least_squares",
                                                         "constant_velocity"]
    assert "window" in written["method_settings"]["cv_least_squares"]
    assert main(["evaluate", str(run), str(data_file), "--observed", "3", "--adapt-steps",
                 "3", "--out", str(ev), "--overwrite"]) == 0
    default_radius = json.loads(ev.read_text())["collision_radius"]
    assert default_radius == pytest.approx(0.25)  # the generating scenario's
    # --radius: a unit the data's default does not know (a radius wider than the scene
    # makes every episode a collision); the table and the JSON name it.
    capsys.readouterr()
    assert main(["evaluate", str(run), str(data_file), "--observed", "3", "--out", str(ev),
                 "--overwrite", "--methods", "constant_velocity", "--radius", "1000"]) == 0
    assert "r = 1000" in capsys.readouterr().out
    wide = json.loads(ev.read_text())
    assert wide["collision_radius"] == 1000.0
    assert wide["results"][0]["collision_rate"] == 1.0
    assert wide["intervals"]["constant_velocity"]["collision"][0] == 1.0  # the table's
    from dataclasses import replace

    other = tmp_path / "other.h5"
    ds = io.load(data_file)
    io.save(replace(ds, dt=0.25), other)
    capsys.readouterr()
    assert main(["evaluate", str(run), str(other), "--observed", "3"]) == 1
    err = capsys.readouterr().err
    assert "do not belong together" in err and "dt" in err
    assert main(["evaluate", str(run), str(data_file), "--observed", "8"]) == 1
    assert "observed steps k=8" in capsys.readouterr().err


def test_learning_commands_report_bad_input(data_file: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "r")]) == 1
    assert "missing.h5" in capsys.readouterr().err
    bad_cfg = tmp_path / "bad.json"
    bad_cfg.write_text(json.dumps({"model": {"no_such_field": 1}}))
    assert main(["train", str(data_file), "--out", str(tmp_path / "r2"), "--config",
                 str(bad_cfg)]) == 1
    assert "no_such_field" in capsys.readouterr().err
    run = tmp_path / "r3"
    run.mkdir()
    (run / "last.pt").write_bytes(b"garbage")
    assert main(["adapt", str(run), str(data_file), "--out", str(tmp_path / "a")]) == 1
    assert "no best.pt" in capsys.readouterr().err  # --checkpoint best means best.pt
    assert main(["adapt", str(run), str(data_file), "--out", str(tmp_path / "a"),
                 "--checkpoint", "last"]) == 1
    assert "corrupt checkpoint" in capsys.readouterr().err
    assert main(["plot", "run", str(tmp_path / "nowhere")]) == 1
