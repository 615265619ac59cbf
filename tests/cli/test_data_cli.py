"""Smoke runs of the data commands on tiny budgets, and their one-line errors."""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest

from madg.cli.main import main
from madg.data import load

TINY = ["--scenario", "crossing", "--episodes", "4", "--horizon", "12", "--seed", "0", "--quiet"]


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc, err, needle):
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.h5"
    assert main(["generate", *TINY, "--out", str(path)]) == 0
    return path


def test_generate_writes_the_file_and_its_settings(tiny, capsys):
    ds = load(tiny)
    assert ds.num_episodes == 4 and ds.horizon == 12 and ds.scenario == "crossing"
    settings = json.loads((tiny.parent / "tiny.h5.settings.json").read_text())
    assert settings["command"] == "generate" and settings["settings"]["seed"] == 0
    assert settings["resolved"]["scenario"]["path_length"] == [6.0, 8.0]
    assert not [p for p in tiny.parent.iterdir() if p.name.endswith(".tmp")]


def test_generate_prints_a_summary(tmp_path, capsys):
    rc, out, _ = _run(capsys, "generate", *TINY[:-1], "--episodes", "2", "--out", tmp_path / "s.h5")
    assert rc == 0
    assert "wrote" in out and "collision rate" in out and "split:" in out


def test_info_prints_contents_and_statistics(tiny, capsys):
    rc, out, _ = _run(capsys, "info", tiny)
    assert rc == 0
    for needle in ("format version 1", "scenario crossing", "states (4, 13, 2, 4)",
                   "param weights: (4, 2, 3) (goal_distance", "collision rate", "goal-reach rate",
                   "interaction rate", "minimum distance"):
        assert needle in out, needle
    rc, out, _ = _run(capsys, "info", tiny, "--json")
    doc = json.loads(out)
    assert doc["episodes"] == 4 and "collision_rate" in doc["stats"]


def test_existing_output_is_refused(tiny, capsys):
    before = hashlib.sha256(tiny.read_bytes()).hexdigest()
    rc, _, err = _run(capsys, "generate", *TINY, "--out", tiny)
    _one_line_error(rc, err, "exists; pass --overwrite")
    assert hashlib.sha256(tiny.read_bytes()).hexdigest() == before


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--episodes", "0"], "episodes must be >= 1"),
        (["--scenario", "circle", "--agents", "1"], "num_agents must be 2 to 16"),
        (["--shard", "5/2"], "shard must be I/N"),
        (["--options", "[1, 2]"], "options must be a JSON object"),
    ],
)
def test_impossible_generate_settings(tmp_path, capsys, args, needle):
    rc, _, err = _run(capsys, "generate", "--out", tmp_path / "x.h5", *args)
    _one_line_error(rc, err, needle)
    assert not (tmp_path / "x.h5").exists()


def test_unwritable_output_path(tmp_path, capsys):
    rc, _, err = _run(capsys, "generate", *TINY, "--out", tmp_path / "no" / "x.h5")
    _one_line_error(rc, err, "does not exist")


def test_truncated_and_foreign_files(tiny, tmp_path, capsys):
    data = tiny.read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 3])
    rc, _, err = _run(capsys, "info", tmp_path / "cut.h5")
    _one_line_error(rc, err, "truncated")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    rc, _, err = _run(capsys, "info", tmp_path / "foreign.h5")
    _one_line_error(rc, err, "not a madg data set")


def test_shards_merge_to_the_one_run_file(tiny, tmp_path, capsys):
    paths = []
    for i in range(2):
        p = tmp_path / f"s{i}.h5"
        assert main(["generate", *TINY, "--shard", f"{i}/2", "--out", str(p)]) == 0
        paths.append(p)
    rc, _, err = _run(capsys, "merge", paths[0], "--out", tmp_path / "part.h5")
    _one_line_error(rc, err, "--allow-incomplete")
    rc, _, _ = _run(capsys, "merge", paths[1], paths[0], "--out", tmp_path / "all.h5")
    assert rc == 0
    digest = hashlib.sha256((tmp_path / "all.h5").read_bytes()).hexdigest()
    assert digest == hashlib.sha256(tiny.read_bytes()).hexdigest()


def test_export_and_import_round_trip(tiny, tmp_path, capsys):
    rc, _, _ = _run(capsys, "export", tiny, "--out", tmp_path / "a.npz")
    assert rc == 0 and (tmp_path / "a.npz.settings.json").exists()
    rc, out, _ = _run(capsys, "import", tmp_path / "a.npz", "--out", tmp_path / "b.h5")
    assert rc == 0 and "imported" in out
    a, b = load(tiny), load(tmp_path / "b.h5")
    assert np.array_equal(a.states.numpy(), b.states.numpy())
    rc, _, _ = _run(capsys, "export", tiny, "--out", tmp_path / "demo.h5", "--format", "demo_data")
    assert rc == 0
    rc, _, _ = _run(capsys, "import", tmp_path / "demo.h5", "--out", tmp_path / "c.h5")
    # The layout has no dynamics field: madg's export records them, so they come back.
    assert rc == 0 and load(tmp_path / "c.h5").dynamics == a.dynamics == "double_integrator"


def test_import_of_wrong_shaped_arrays(tmp_path, capsys):
    np.savez(tmp_path / "bad.npz", states=np.zeros((2, 5, 2, 4)), controls=np.zeros((2, 5, 2, 2)),
             dt=0.1)
    rc, _, err = _run(capsys, "import", tmp_path / "bad.npz", "--out", tmp_path / "x.h5")
    _one_line_error(rc, err, "'controls' must be")
    assert not (tmp_path / "x.h5").exists()


def test_plot_dataset_writes_the_figures(tiny, tmp_path, capsys):
    out = tmp_path / "fig"
    rc, stdout, _ = _run(capsys, "plot", "dataset", tiny, "--out", out, "--episode", "1")
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["episode_1.gif", "fig2_episode_1.png", "fig3_all_episodes.png",
                     "plot_settings.json"]
    assert (out / "fig2_episode_1.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "episode_1.gif").read_bytes()[:3] == b"GIF"
    rc, _, err = _run(capsys, "plot", "dataset", tiny, "--out", out, "--episode", "9")
    _one_line_error(rc, err, "episode 9 out of range")
