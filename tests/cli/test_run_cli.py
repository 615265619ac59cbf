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
    assert {"madg", "constant_velocity", "behaviour_cloning", "oracle", "mairl"} <= methods
    for row in metrics["rows"]:
        assert {"method", "metric", "mean", "std", "seeds"} <= set(row)
    for fig in ("fig2_episode", "fig3_all_episodes", "fig4_losses", "fig5_predictions",
                "error_by_horizon", "adaptation_k"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000
    assert json.loads((out / "settings.json").read_text())["study"]["quick"] is True
    # An existing report is not overwritten without --overwrite.
    assert main(["run", "--quick", "--out", str(out)]) == 1


def test_run_rejects_unknown_config_keys(tmp_path: Path) -> None:
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps({"not_a_setting": 1}))
    assert main(["run", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 1
