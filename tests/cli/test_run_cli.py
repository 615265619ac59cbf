"""`madg run --quick` end to end: the report, its metrics and figures are written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from madg.cli.main import main


@pytest.mark.slow
def test_madg_run_quick_writes_report(tmp_path: Path) -> None:
    out = tmp_path / "report"
    assert main(["run", "--quick", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "## Held-out agents" in report and "## Ablations" in report
    metrics = json.loads((out / "metrics.json").read_text())
    methods = {r["method"] for r in metrics["rows"]}
    assert {"madg", "constant_velocity", "behaviour_cloning", "oracle", "mairl",
            "cv_least_squares", "recurrent_bc", "forecaster", "inverse_game",
            "learned_game", "ablation:all_terms"} <= methods
    assert "## Comparisons" in report and "## Targets" in report and "seed 7" in report
    assert all(t["verdict"] in ("met", "missed", "undecided") for t in metrics["targets"])
    assert len(metrics["episodes"]["learned_game"]["ade"][0]) > 0  # the bootstrap's input
    settings = json.loads((out / "settings.json").read_text())
    assert "learned_game" in settings["methods"] and "inverse_game" in settings["methods"]
    for row in metrics["rows"]:
        assert {"method", "metric", "mean", "std", "seeds"} <= set(row)
    for fig in ("fig2_episode", "fig3_all_episodes", "fig4_losses", "fig5_predictions",
                "fig5_learned_game", "fig5_inverse_game", "error_by_horizon", "adaptation_k"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000
    assert json.loads((out / "settings.json").read_text())["study"]["quick"] is True
    # An existing report is not overwritten without --overwrite.
    assert main(["run", "--quick", "--out", str(out)]) == 1


def test_run_rejects_unknown_config_keys(tmp_path: Path) -> None:
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps({"not_a_setting": 1}))
    assert main(["run", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 1


@pytest.mark.slow
def test_run_sends_the_jobs_to_an_existing_dask_scheduler(tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    args = ["run", "--quick", "--no-mairl", "--ablations", "--baselines", "constant_velocity",
            "oracle"]
    assert main([*args, "--out", str(tmp_path / "here")]) == 0
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster, \
            Client(cluster) as client:
        assert main([*args, "--scheduler", cluster.scheduler_address,
                     "--out", str(tmp_path / "there")]) == 0
        done = client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.task_prefixes))
    assert done >= 1  # the jobs ran on that cluster

    def numbers(out: Path) -> list[object]:
        rows = json.loads((out / "metrics.json").read_text())["rows"]
        return [(r["method"], r["metric"], r["values"]) for r in rows
                if r["metric"] not in ("train_seconds", "runtime_s", "fit_seconds")]  # timings

    here, there = numbers(tmp_path / "here"), numbers(tmp_path / "there")
    assert {r[0] for r in here} >= {"madg", "constant_velocity", "oracle"}
    assert here == there


def test_run_reports_an_unreachable_scheduler_in_one_line(tmp_path: Path, capsys) -> None:
    import dask

    out = tmp_path / "r"
    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        assert main(["run", "--quick", "--scheduler", "tcp://127.0.0.1:9", "--out",
                     str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Dask cluster" in err[0]


@pytest.mark.slow
def test_run_methods_selects_the_methods_of_the_study(tmp_path: Path) -> None:
    out = tmp_path / "r"
    assert main(["run", "--quick", "--no-mairl", "--ablations", "--methods",
                 "constant_velocity", "oracle", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {r["method"] for r in metrics["rows"]} == {"constant_velocity", "oracle"}
    assert "madg" not in metrics["episodes"]
    assert json.loads((out / "settings.json").read_text())["study"]["methods"] == [
        "constant_velocity", "oracle"]


def test_run_methods_rejects_an_unknown_name_in_one_line(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    assert main(["run", "--quick", "--methods", "madg", "bogus", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0] and "forecaster" in err[0]
    assert not out.exists()


def test_run_on_a_scenario_variant_generates_its_data_with_the_options(tmp_path: Path) -> None:
    # The track where private weights matter: wider weight ranges and a population of
    # recurring agents, every data set of the study generated with them.
    from madg.data import io

    out = tmp_path / "r"
    options = '{"goal_weight": [0.25, 4.0], "inverse_distance_weight": [0.5, 12.0]}'
    assert main(["run", "--quick", "--no-mairl", "--ablations", "--methods",
                 "constant_velocity", "--options", options, "--population", "6",
                 "--out", str(out)]) == 0
    data = io.load(out / "data" / "crossing.h5")
    w = data.params["weights"]
    assert float(w[..., 0].max()) > 1.5 or float(w[..., 1].max()) > 3.0  # beyond the default
    assert float(w[..., 0].min()) >= 0.25 and float(w[..., 1].max()) <= 12.0
    assert data.agent_ids is not None and int(data.agent_ids.max()) < 6
    assert data.settings["generate"]["population"] == 6
    assert json.loads((out / "settings.json").read_text())["study"]["options"] == options
    assert "Scenario options" in (out / "report.md").read_text()


def test_run_refuses_options_that_are_not_a_json_object(tmp_path: Path, capsys) -> None:
    out = tmp_path / "r"
    assert main(["run", "--quick", "--options", "[1, 2]", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "options must be a JSON object" in err[0]
    assert not out.exists()


@pytest.mark.slow
def test_a_population_study_labels_madgs_initial_row_as_the_identities_embeddings(
        tmp_path: Path) -> None:
    # With agent identities the test agents' embeddings are their identities' learned
    # ones (nothing to adapt): the row is not the mean embedding, and no adaptation gain.
    out = tmp_path / "r"
    assert main(["run", "--quick", "--no-mairl", "--ablations", "--methods", "madg",
                 "--population", "6", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    rows = {r["method"] for r in metrics["rows"]}
    assert "madg (identities' embeddings)" in rows and "madg (mean embedding)" not in rows
    assert "adaptation cuts ADE" not in (out / "report.md").read_text()
