"""The command line itself: one subcommand per registered command, flags built from the
settings dataclasses, a config file that only supplies defaults, one-line errors, and
progress lines when stdout is not a terminal."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, fields
from pathlib import Path

import pytest
import tyro

from madg.cli.main import commands, main, option_flag, option_value, parse
from madg.learn.config import LossConfig, ModelConfig, TrainConfig
from madg.learn.presets import preset


def _help(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as e:
        main([*argv, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    cmds = commands()
    assert {"generate", "train", "adapt", "run", "evaluate", "bench solver", "plot dataset",
            "plot run", "info", "merge", "import", "export"} <= set(cmds)
    top = _help(capsys)
    for name in cmds:
        assert name.split()[0] in top, name
    for name in (n for n in cmds if " " in n):  # each two-word command under its group
        head, tail = name.split()
        assert tail in _help(capsys, head), name
        assert f"madg {name}" in _help(capsys, head, tail), name
    assert main([]) == 2 and "generate" in capsys.readouterr().out


def test_unknown_command_and_flag_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["nope"], ["generate", "--no-such-flag", "1", "--out", "x.h5"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    capsys.readouterr()


def _cfg(tmp_path: Path, obj: dict[str, object]) -> str:
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(obj))
    return str(path)


TRAIN = ["train", "data.h5", "--out", "run"]


def test_explicit_flag_beats_the_config_file_even_at_the_default(tmp_path: Path) -> None:
    default = TrainConfig().epochs
    cfg = _cfg(tmp_path, {"epochs": 5, "lr": 0.5, "model": {"embedding_dim": 2},
                          "loss": {"ece": 0.3}})
    _, s = parse([*TRAIN, "--config", cfg])
    assert (s.train.epochs, s.train.lr, s.train.model.embedding_dim, s.train.loss.ece) == (
        5, 0.5, 2, 0.3)
    _, s = parse([*TRAIN, "--config", cfg, "--epochs", str(default)])
    assert s.train.epochs == default == 100
    assert s.train.lr == 0.5  # the file's other values stay
    _, s = parse([*TRAIN, f"--epochs={default}", "--config", cfg, "--model.embedding-dim",
                  str(ModelConfig().embedding_dim), "--w-ece", str(LossConfig().ece)])
    assert s.train.epochs == default
    assert s.train.model.embedding_dim == ModelConfig().embedding_dim
    assert s.train.loss.ece == LossConfig().ece
    # Without a flag the file wins over the preset, and the preset over the defaults.
    _, s = parse([*TRAIN, "--preset", "quick", "--config", _cfg(tmp_path, {"lr": 0.25})])
    assert s.train.lr == 0.25 and s.train.epochs == preset("quick").epochs != default


def test_train_flags_are_the_config_fields(tmp_path: Path) -> None:
    """Every TrainConfig field is a flag (nested ones as --model.* / --loss.*), and the
    short names of today's command line still reach the same fields."""
    _, s = parse([*TRAIN, "--dynamics", "known", "--policy", "joint", "--embedding", "index",
                  "--logdet", "exact", "--rollout-steps", "3", "--w-dynamics", "2",
                  "--w-entropy", "0.2", "--w-acceleration", "0.3", "--w-embedding", "0.4",
                  "--seed", "7", "--batch-size", "64", "--lr", "0.01", "--device", "cpu",
                  "--model.policy-hidden", "32", "--loss.correction", "0", "--patience", "3"])
    t = s.train
    assert (t.model.dynamics, t.model.policy, t.model.embedding) == ("known", "joint", "index")
    assert (t.loss.logdet, t.loss.rollout_steps, t.loss.dynamics, t.loss.entropy,
            t.loss.acceleration, t.loss.embedding) == ("exact", 3, 2.0, 0.2, 0.3, 0.4)
    assert (t.seed, t.batch_size, t.lr, t.patience) == (7, 64, 0.01, 3)
    assert t.model.policy_hidden == 32 and t.loss.correction == 0.0
    top = {f.name for f in fields(TrainConfig)} - {"model", "loss"}
    assert top <= {f.name for f in fields(type(s.train))}
    assert not {f.name for f in fields(type(s))} & top  # no field declared twice


def test_config_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*TRAIN, "--config", str(tmp_path / "none.json")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("madg train: error:") and "none.json" in err[0]
    assert main([*TRAIN, "--config", _cfg(tmp_path, {"epochs": 0})]) == 1
    assert "epochs must be >= 1" in capsys.readouterr().err
    assert main([*TRAIN, "--epochs", "0"]) == 1
    assert "epochs must be >= 1" in capsys.readouterr().err


def test_option_scanning() -> None:
    args = ["x", "--config", "a.json", "--out=o", "--config=b.json", "--resume", "--no-resume"]
    assert option_value(args, "config") == "b.json"
    assert option_value(args, "out") == "o" and option_value(args, "preset") is None
    assert not option_flag(args, "resume") and option_flag(args[:-1], "resume")


def _madg(*argv: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``madg ARGS`` in a subprocess with stdout piped (not a terminal)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("FORCE_COLOR", None)
    return subprocess.run([sys.executable, "-m", "madg.cli.main", *map(str, argv)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600, check=False)


@pytest.mark.slow
def test_progress_lines_when_stdout_is_not_a_terminal(tmp_path: Path) -> None:
    gen = _madg("generate", "--scenario", "crossing", "--episodes", "12", "--horizon", "8",
                "--seed", "0", "--out", tmp_path / "d.h5", cwd=tmp_path)
    assert gen.returncode == 0, gen.stderr
    lines = gen.stdout.splitlines()
    stage = [i for i, ln in enumerate(lines) if ln.startswith("crossing, 12 episodes: solving")]
    assert stage and stage[-1] < next(i for i, ln in enumerate(lines) if ln.startswith("wrote"))
    assert "\x1b[" not in gen.stdout  # plain text, no terminal control codes

    from madg.data import io
    from madg.testing import goal_seeking

    io.save(goal_seeking(E=12, T=8), tmp_path / "g.h5")
    tr = _madg("train", tmp_path / "g.h5", "--out", tmp_path / "run", "--preset", "quick",
               "--epochs", "3", "--dynamics", "known", "--val-observed", "3", "--threads", "1",
               "--no-figures", cwd=tmp_path)
    assert tr.returncode == 0, tr.stderr
    epochs = [ln for ln in tr.stdout.splitlines() if ln.startswith("train: ")]
    assert [ln.split()[1] for ln in epochs] == ["1/3", "2/3", "3/3"], tr.stdout
    assert all("val " in ln and "ade=" in ln for ln in epochs)
    assert tr.stdout.splitlines()[-1].startswith("trained 3 epochs")


@pytest.mark.parametrize(
    ("config", "needle"),
    [
        ({"model": {"pooling": "sum"}}, "model.pooling must be one of 'mean', 'max'"),
        ({"epochs": "five"}, "epochs must be int, got 'five'"),
        ({"loss": {"logdet": "x"}}, "loss.logdet must be one of"),
        ({"dtype": "float16"}, "dtype must be one of"),
        ({"model": {"control_dim": 0}}, "model.control_dim must be >= 1"),
        ({"lr": True}, "lr must be float"),
    ],
)
def test_bad_config_values_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               config: dict[str, object], needle: str) -> None:
    assert main([*TRAIN, "--config", _cfg(tmp_path, config)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_bad_settings_of_the_commands_are_one_line_errors(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from madg.data import io
    from madg.testing import goal_seeking

    data = tmp_path / "g.h5"
    io.save(goal_seeking(E=6, T=6), data)
    assert main(["export", str(data), "--out", str(tmp_path / "g.npz")]) == 0
    cases = [
        (["train", str(data), "--out", str(tmp_path / "r"), "--threads", "0"],
         "threads must be >= 1"),
        (["import", str(tmp_path / "g.npz"), "--out", str(tmp_path / "i.h5"), "--split", "0.5",
          "0.5", "0.5"], "split must be three fractions"),
        (["import", str(tmp_path / "g.npz"), "--out", str(tmp_path / "i.h5"), "--radius", "-1"],
         "radius must be > 0"),
        (["plot", "dataset", str(data), "--out", str(tmp_path / "f"), "--max-episodes", "0"],
         "max_episodes must be >= 1"),
        (["bench", "solver", "--threads", "-2"], "threads must be >= 0"),
    ]
    capsys.readouterr()
    for argv, needle in cases:
        assert main(argv) == 1, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (argv, err)
        assert err[0].startswith(f"madg {argv[0]}")


@dataclass(frozen=True)
class _Toy:
    """A toy command with a config file."""

    path: tyro.conf.Positional[Path]
    """A required positional."""
    count: int = 3
    """A number."""
    name: str = "a"
    """A name."""
    config: Path | None = None
    """JSON file of settings; flags win over it."""


def test_config_defaults_let_explicit_flags_win(tmp_path: Path) -> None:
    import json as json_

    from madg.cli.main import Command, config_defaults

    def load(p: Path) -> dict[str, object]:
        return json_.loads(p.read_text())

    cmds = {"toy": Command(_Toy, lambda s: 0, defaults=config_defaults(_Toy, load))}
    cfg = _cfg(tmp_path, {"count": 7, "name": "b"})
    assert parse(["toy", "p", "--config", cfg], cmds)[1] == _Toy(Path("p"), 7, "b", Path(cfg))
    assert parse(["toy", "p", "--config", cfg, "--count", "3"], cmds)[1].count == 3
    assert parse(["toy", "p"], cmds)[1] == _Toy(Path("p"))
    with pytest.raises(SystemExit):  # the positional stays required
        parse(["toy", "--config", cfg], cmds)


def test_run_explicit_flag_beats_the_config_file_even_at_the_default(tmp_path: Path) -> None:
    from madg.evaluate.study import StudySettings

    default = StudySettings().episodes
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps({"episodes": 40, "seeds": 2}))
    _, s = parse(["run", "--config", str(cfg)])
    assert (s.episodes, s.seeds) == (40, 2)
    _, s = parse(["run", "--config", str(cfg), "--episodes", str(default)])
    assert s.episodes == default and s.seeds == 2
