"""`madg run --resume`: an interrupted study runs only the jobs it had not finished, and
gives the numbers of an uninterrupted one; stale job files are run again."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from madg.cli.main import main
from madg.evaluate.study import cache

ARGS = ["run", "--quick", "--no-mairl", "--ablations", "--methods", "constant_velocity",
        "cv_least_squares", "oracle", "--workers", "1"]


def _rows(out: Path) -> list[tuple[str, str, float]]:
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    return sorted((r["method"], r["metric"], r["mean"]) for r in rows
                  if not r["metric"].endswith("seconds"))


def test_resume_reuses_finished_jobs_and_reruns_the_rest(tmp_path: Path, capsys,
                                                         monkeypatch) -> None:
    out = tmp_path / "report"
    assert main([*ARGS, "--out", str(out)]) == 0
    jobs = sorted(p.name for p in (out / cache.JOBS_DIR).glob("*.pkl"))
    assert jobs == ["constant_velocity-seed0.pkl", "cv_least_squares-seed0.pkl",
                    "oracle-seed0.pkl"]
    first = _rows(out)
    # Interrupted after two jobs: one job file missing; the rest is reused.
    (out / cache.JOBS_DIR / "oracle-seed0.pkl").unlink()
    capsys.readouterr()
    assert main([*ARGS, "--out", str(out), "--resume"]) == 0
    assert "2 of 3 jobs reused" in capsys.readouterr().out
    assert _rows(out) == first
    assert "Resumed: 2 of 3" in (out / "report.md").read_text()
    # Without --resume a non-empty report directory is still refused.
    assert main([*ARGS, "--out", str(out)]) == 1
    # Other source code: nothing is reused.
    cache.source_fingerprint.cache_clear()
    monkeypatch.setattr(cache, "source_fingerprint", lambda: "other")
    capsys.readouterr()
    assert main([*ARGS, "--out", str(out), "--resume"]) == 0
    assert "reused" not in capsys.readouterr().out
    assert _rows(out) == first


def test_other_settings_are_not_reused(tmp_path: Path) -> None:
    from madg.evaluate.study.results import Results, RunKey
    from madg.evaluate.study.settings import StudySettings

    key = RunKey("oracle")
    a, b = StudySettings(observed=10), StudySettings(observed=12)
    fa, fb = cache.study_fingerprint(a), cache.study_fingerprint(b)
    assert fa != fb
    assert cache.study_fingerprint(StudySettings(observed=10, workers=4)) == fa
    r = Results()
    r.add("oracle", "ade", 0.5)
    cache.save_job(tmp_path, key, r, 1.0, fa)
    got = cache.load_job(tmp_path, key, fa)
    assert got is not None and got[0].values == r.values and got[1] == 1.0
    assert cache.load_job(tmp_path, key, fb) is None
    assert cache.load_job(tmp_path, RunKey("oracle", seed=1), fa) is None
    cache.job_file(tmp_path, key).write_bytes(b"truncated")
    assert cache.load_job(tmp_path, key, fa) is None


@pytest.mark.parametrize("key,name", [
    (("madg", "episodes_100", 2, 0, None), "madg-episodes_100-seed2.pkl"),
    (("forecaster", None, 0, 1, 5), "forecaster-seed0-data1-k5.pkl"),
])
def test_job_files_are_named_by_their_key(tmp_path: Path, key, name) -> None:
    from madg.evaluate.study.results import RunKey

    assert cache.job_file(tmp_path, RunKey(*key)).name == name


def test_report_only_writes_the_report_of_the_finished_jobs_and_runs_none(
        tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    assert main([*ARGS, "--out", str(out)]) == 0
    full = _rows(out)
    (out / cache.JOBS_DIR / "oracle-seed0.pkl").unlink()  # interrupted before the oracle
    capsys.readouterr()
    assert main([*ARGS, "--out", str(out), "--report-only"]) == 0
    said = capsys.readouterr().out
    assert "report only: 1 jobs missing (oracle (seed 0))" in said
    assert not (out / cache.JOBS_DIR / "oracle-seed0.pkl").exists()  # it did not run
    rows = _rows(out)
    assert {m for m, _, _ in rows} == {m for m, _, _ in full} - {"oracle"}
    assert set(rows) <= set(full)  # the finished jobs' numbers, unchanged
    assert "Report only: 1 of 3 jobs had not finished" in (out / "report.md").read_text()
