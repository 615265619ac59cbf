"""Bad input of ``madg run`` and ``madg evaluate``: a non-zero exit, one line on stderr
naming the problem, no traceback, nothing left on disk, checked before any work."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from madg.cli.main import main


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def _file(tmp: Path, name: str, text: str = "x") -> Path:
    p = tmp / name
    p.write_text(text)
    return p


# (id, argv given the temporary directory, a word the one line must hold)
CASES: list[tuple[str, Callable[[Path], list[str]], str]] = [
    ("evaluate negative adapt steps", lambda t: ["evaluate", str(t / "run"), str(t / "d.h5"),
                                                 "--adapt-steps", "-1"], "adapt-steps"),
    ("evaluate existing out", lambda t: ["evaluate", str(t / "run"), str(t / "d.h5"), "--out",
                                         str(_file(t, "ev.json"))], "--overwrite"),
    ("evaluate out below a file", lambda t: ["evaluate", str(t / "run"), str(t / "d.h5"),
                                             "--out", str(_file(t, "f") / "ev.json")],
     "is a file"),
    ("evaluate unknown method", lambda t: ["evaluate", str(t / "run"), str(t / "d.h5"),
                                           "--methods", "bogus"], "forecaster"),
    ("run zero episodes", lambda t: ["run", "--episodes", "0"], "episodes"),
    ("run zero seeds", lambda t: ["run", "--seeds", "0"], "seeds"),
    ("run unknown ablation", lambda t: ["run", "--ablations", "bogus"], "no_ece"),
    ("run unknown baseline", lambda t: ["run", "--baselines", "bogus"], "learned_game"),
    ("run negative workers", lambda t: ["run", "--workers", "-1"], "workers"),
    ("run out is a file", lambda t: ["run", "--out", str(_file(t, "report"))],
     "is an existing file"),
    ("run config of the wrong type", lambda t: [
        "run", "--config", str(_file(t, "c.json", json.dumps({"episodes": "many"})))],
     "episodes"),
    ("run unknown device", lambda t: ["run", "--device", "bogus"], "device"),
    # found by fuzzing the flags: these ran (or failed in a job, after the data set)
    ("run k past the episodes", lambda t: ["run", "--observed", "100"], "1..59"),
    ("run k past a shorter horizon", lambda t: [
        "run", "--options", json.dumps({"horizon": 20}), "--observed", "20"], "1..19"),
    ("run zero adaptation k", lambda t: ["run", "--adaptation-ks", "0"], "adaptation_ks"),
    ("run no MA-IRL demonstrations", lambda t: ["run", "--mairl-demos", "0"], "mairl_demos"),
    ("run negative MA-IRL iterations", lambda t: ["run", "--mairl-iterations", "-1"],
     "mairl_iterations"),
]


@pytest.mark.parametrize(("argv", "word"), [(c[1], c[2]) for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input_fails_in_one_line_before_any_work(
        argv: Callable[[Path], list[str]], word: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)  # the default --out (report/) would land here
    args = argv(tmp_path)
    before = _files(tmp_path)
    contents = {p: p.read_bytes() for p in before if p.is_file()}
    capsys.readouterr()
    assert main(args) != 0
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert "Traceback" not in captured.err and word in err[0], err[0]
    assert _files(tmp_path) == before  # nothing written, no directory started
    assert {p: p.read_bytes() for p in contents} == contents
