"""Every bad input of the command line is a one-line error that touches nothing.

Table-driven: each case runs ``madg`` in-process in a fresh folder and asserts a
non-zero exit, exactly one line on stderr naming the problem, no traceback, no output
file or directory left behind, and no existing file changed (contents and kind).
Interruption (SIGINT, SIGTERM) is checked on a real process.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from madg.cli.main import main
from madg.data import io

TINY = ["--scenario", "crossing", "--episodes", "10", "--horizon", "12", "--seed", "0", "--quiet"]


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny data set, its npz export and a tiny trained run (shared, read-only)."""
    root = tmp_path_factory.mktemp("assets")
    data = root / "tiny.h5"
    assert main(["generate", *TINY, "--out", str(data)]) == 0
    npz = root / "tiny.npz"
    assert main(["export", str(data), "--out", str(npz)]) == 0
    run = root / "run"
    assert main(["train", str(data), "--out", str(run), "--preset", "quick", "--epochs", "1",
                 "--no-progress", "--no-figures", "--threads", "1"]) == 0
    return {"data": data, "npz": npz, "run": run}


def _snapshot(root: Path) -> dict[str, tuple[str, str]]:
    """Every entry below root: its kind and (for regular files) a content hash."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            mode = p.lstat().st_mode
            if stat.S_ISREG(mode):
                out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            elif stat.S_ISFIFO(mode):
                out[str(p)] = ("fifo", "")
            elif stat.S_ISDIR(mode):
                out[str(p)] = ("dir", "")
            else:
                out[str(p)] = ("other", "")
    return out


def _npz(w: Path, src: Path, name: str, **changes: object) -> Path:
    arrays = dict(np.load(src, allow_pickle=False))
    for k, v in changes.items():
        if v is None:
            arrays.pop(k, None)
        else:
            arrays[k] = v  # type: ignore[assignment]
    out = w / name
    np.savez(out, **arrays)
    return out


def _dataset_file(w: Path, src: Path, name: str, edit: Callable[[io.Dataset], io.Dataset]) -> Path:
    out = w / name
    io.save(edit(io.load(src)), out)
    return out


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    needle: str
    setup: Callable[[Path, dict[str, Path]], None] | None = None
    extra: dict[str, str] = field(default_factory=dict)


def _fifo(name: str) -> Callable[[Path, dict[str, Path]], None]:
    def make(w: Path, a: dict[str, Path]) -> None:
        os.mkfifo(w / name)

    return make


def _copy_data(w: Path, a: dict[str, Path]) -> None:
    (w / "d.h5").write_bytes(a["data"].read_bytes())


def _file(name: str, text: str = "x") -> Callable[[Path, dict[str, Path]], None]:
    def make(w: Path, a: dict[str, Path]) -> None:
        (w / name).write_text(text)

    return make


def _npz_case(**changes: object) -> Callable[[Path, dict[str, Path]], None]:
    def make(w: Path, a: dict[str, Path]) -> None:
        _npz(w, a["npz"], "in.npz", **changes)

    return make


def _float_ids(w: Path, a: dict[str, Path]) -> None:
    # One row per episode of the file (a wrong shape would fail for another reason).
    with np.load(a["npz"]) as z:
        E, N = z["states"].shape[0], z["states"].shape[2]
    _npz(w, a["npz"], "in.npz", agent_ids=np.tile(np.array([0.2, 0.7])[:N], (E, 1)))


def _huge_states(w: Path, a: dict[str, Path]) -> None:
    # Finite, but squared distances overflow: the statistics printed inf and NaN.
    with np.load(a["npz"]) as z:
        states = z["states"] * 1e200
    _npz(w, a["npz"], "in.npz", states=states)


def _positions_tiny_dt(w: Path, a: dict[str, Path]) -> None:
    # Finite positions whose derived velocities overflow: was "states contain NaN or inf".
    with np.load(a["npz"]) as z:
        pos = z["states"][..., :2]
    _npz(w, a["npz"], "in.npz", states=None, controls=None, positions=pos, dt=1e-320)


def _states_edit(cut: int, **changes: object) -> Callable[[Path, dict[str, Path]], None]:
    # The npz's states cut to their first `cut` entries, other arrays changed.
    def make(w: Path, a: dict[str, Path]) -> None:
        with np.load(a["npz"]) as z:
            states = z["states"][..., :cut]
        _npz(w, a["npz"], "in.npz", states=states, **changes)

    return make


def _empty_controls(w: Path, a: dict[str, Path]) -> None:
    with np.load(a["npz"]) as z:
        c = z["controls"][..., :0]
    _npz(w, a["npz"], "in.npz", controls=c, dynamics="unknown")


def _huge_demo_data(w: Path, a: dict[str, Path]) -> None:
    import h5py

    rows = np.random.default_rng(0).normal(size=(20, 6, 3)) * 1e200
    with h5py.File(w / "demo.h5", "w") as f:
        f.create_dataset("demo_data", data=rows)


def _nan_params(w: Path, a: dict[str, Path]) -> None:
    import h5py

    p = w / "nan.h5"
    p.write_bytes(a["data"].read_bytes())
    with h5py.File(p, "r+") as f:
        def first_param(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset) and "param" in name and obj.dtype.kind == "f":
                v = obj[...]
                v.flat[0] = np.nan
                obj[...] = v
                raise StopIteration
        with contextlib.suppress(StopIteration):
            f.visititems(first_param)


def _one_state(w: Path, a: dict[str, Path]) -> None:
    # Controls kept: without them the missing control size would be the first complaint.
    _dataset_file(w, a["data"], "n1.h5", lambda d: replace(
        d, states=d.states[..., :1].contiguous(), dynamics="unknown"))


def _no_agents(w: Path, a: dict[str, Path]) -> None:
    _dataset_file(w, a["data"], "n0.h5", lambda d: replace(
        d, states=d.states[:, :, :0].contiguous(), params={}, weight_names=(),
        controls=None if d.controls is None else d.controls[:, :, :0].contiguous(),
        dynamics="unknown"))


def _two_train_episodes(w: Path, a: dict[str, Path]) -> None:
    def edit(d: io.Dataset) -> io.Dataset:
        split = torch.full_like(d.split, 2)
        split[:2], split[2] = 0, 1
        return replace(d, split=split)

    _dataset_file(w, a["data"], "few.h5", edit)


def _run_copy(w: Path, a: dict[str, Path]) -> None:
    import shutil

    shutil.copytree(a["run"], w / "run")


def _run_without_best(w: Path, a: dict[str, Path]) -> None:
    _run_copy(w, a)
    (w / "run" / "best.pt").unlink()


def _bad_logdet(w: Path, a: dict[str, Path]) -> None:
    (w / "cfg.json").write_text(json.dumps({"loss": {"logdet": "bogus"}}))


def _bad_study(w: Path, a: dict[str, Path]) -> None:
    (w / "study.json").write_text(json.dumps({"episodes": "many"}))


D, N, R = "{data}", "{npz}", "{run}"
GEN = ("generate", *TINY)
CASES = [
    # --out that is not a regular file, or that is an input
    Case("merge-fifo", ("merge", D, "--out", "{w}/f", "--overwrite"), "not a regular file",
         _fifo("f")),
    Case("generate-fifo", (*GEN, "--out", "{w}/f", "--overwrite"), "not a regular file",
         _fifo("f")),
    Case("generate-settings-fifo", (*GEN, "--out", "{w}/x.h5"), "not a regular file",
         _fifo("x.h5.settings.json")),
    Case("export-fifo", ("export", D, "--out", "{w}/f.npz", "--overwrite"), "not a regular file",
         _fifo("f.npz")),
    Case("import-fifo", ("import", N, "--out", "{w}/f", "--overwrite"), "not a regular file",
         _fifo("f")),
    Case("export-onto-input", ("export", "{w}/d.h5", "--out", "{w}/d.h5", "--overwrite"),
         "input", _copy_data),
    Case("merge-onto-input", ("merge", "{w}/d.h5", "--out", "{w}/d.h5", "--overwrite"),
         "input", _copy_data),
    # non-finite settings
    Case("temperature-nan", (*GEN, "--temperature", "nan", "--out", "{w}/x.h5"), "temperature"),
    Case("temperature-inf", (*GEN, "--temperature", "inf", "--out", "{w}/x.h5"), "temperature"),
    Case("process-noise-nan", (*GEN, "--process-noise", "nan", "--out", "{w}/x.h5"),
         "process"),
    Case("tolerance-nan", (*GEN, "--tolerance", "nan", "--out", "{w}/x.h5"), "tolerance"),
    Case("control-noise-inf", (*GEN, "--sampling", "isotropic", "--control-noise", "inf",
                               "--out", "{w}/x.h5"), "control_noise"),
    Case("dt-inf", (*GEN, "--dt", "inf", "--out", "{w}/x.h5"), "dt"),
    Case("split-nan", (*GEN, "--split", "nan", "0.5", "0.5", "--out", "{w}/x.h5"), "split"),
    Case("options-nan", (*GEN, "--options", '{"path_length": [NaN, 7]}', "--out", "{w}/x.h5"),
         "path_length"),
    Case("train-lr-nan", ("train", D, "--out", "{w}/r", "--lr", "nan"), "lr"),
    Case("train-weight-inf", ("train", D, "--out", "{w}/r", "--w-ece", "inf"), "finite"),
    # import's split
    Case("import-split-sum", ("import", N, "--split", "0.5", "0.5", "0.5", "--out", "{w}/i.h5"),
         "split"),
    # memory
    Case("generate-huge-horizon", (*GEN, "--horizon", "10000000", "--out", "{w}/x.h5"),
         "memory"),
    Case("generate-huge-episodes", (*GEN, "--episodes", "100000000000", "--out", "{w}/x.h5"),
         "memory"),
    # import of bad files
    Case("import-directory", ("import", "{w}", "--out", "{w}/i.h5"), "directory"),
    Case("import-npz-no-episodes", ("import", "{w}/in.npz", "--out", "{w}/i.h5"), "episode",
         _npz_case(states=np.zeros((0, 5, 2, 4)), controls=None, split=None, agent_ids=None)),
    Case("import-npz-dt-shape", ("import", "{w}/in.npz", "--out", "{w}/i.h5"), "dt",
         _npz_case(dt=np.array([0.1, 0.2]))),
    Case("import-npz-object-array", ("import", "{w}/in.npz", "--out", "{w}/i.h5"), "object",
         _npz_case(weight_names=np.array([1, "a"], dtype=object))),
    Case("import-npz-float-ids", ("import", "{w}/in.npz", "--out", "{w}/i.h5"), "integers",
         _float_ids),
    Case("info-nan-params", ("info", "{w}/nan.h5"), "NaN", _nan_params),
    Case("import-npz-huge-states", ("import", "{w}/in.npz", "--out", "{w}/i.h5"),
         "'states' reach 4.42e+200", _huge_states),
    Case("import-npz-velocity-overflow", ("import", "{w}/in.npz", "--out", "{w}/i.h5"),
         "velocities derived from 'positions'", _positions_tiny_dt),
    # a built-in dynamics name on states of another size: nonsense statistics, then
    # tracebacks in madg train and train-game
    Case("import-npz-dynamics-state-size", ("import", "{w}/in.npz", "--out", "{w}/i.h5"),
         "dynamics 'double_integrator' have 4 states per agent, the states have 2",
         _states_edit(cut=2, controls=None)),
    Case("import-npz-state-size-1", ("import", "{w}/in.npz", "--out", "{w}/i.h5"),
         "'states' need at least 2 entries per agent",
         _states_edit(cut=1, controls=None, dynamics="unknown")),
    Case("import-npz-controls-empty", ("import", "{w}/in.npz", "--out", "{w}/i.h5"),
         "'controls' have no entries", _empty_controls),
    Case("import-demo-data-huge", ("import", "{w}/demo.h5", "--out", "{w}/i.h5"),
         "demo.h5: states reach", _huge_demo_data),
    # --options
    Case("options-null", (*GEN, "--options", '{"path_length": null}', "--out", "{w}/x.h5"),
         "path_length"),
    Case("options-not-object", (*GEN, "--options", "[1, 2]", "--out", "{w}/x.h5"), "object"),
    Case("options-wrong-type", (*GEN, "--options", '{"path_length": "far"}', "--out",
                                "{w}/x.h5"), "path_length"),
    Case("options-float-horizon", (*GEN, "--options", '{"horizon": 2.5}', "--out", "{w}/x.h5"),
         "horizon"),
    # range messages agree
    Case("horizon-negative", (*GEN, "--horizon", "-3", "--out", "{w}/x.h5"), ">= 1"),
    Case("horizon-zero", (*GEN, "--horizon", "0", "--out", "{w}/x.h5"), ">= 1"),
    # train
    Case("train-threads-0", ("train", D, "--out", "{w}/r", "--threads", "0"), "threads"),
    Case("train-threads-neg", ("train", D, "--out", "{w}/r", "--threads", "-1"), "threads"),
    Case("train-out-file", ("train", D, "--out", "{w}/file"), "file", _file("file")),
    Case("train-bad-logdet", ("train", D, "--out", "{w}/r", "--config", "{w}/cfg.json"),
         "logdet", _bad_logdet),
    Case("train-state-size-1", ("train", "{w}/n1.h5", "--out", "{w}/r", "--preset", "quick"),
         "state", _one_state),
    Case("train-no-agents", ("train", "{w}/n0.h5", "--out", "{w}/r", "--preset", "quick"),
         "agents", _no_agents),
    # adapt
    Case("adapt-steps", ("adapt", R, D, "--out", "{w}/a", "--steps", "-1"), "steps"),
    Case("adapt-lr-neg", ("adapt", R, D, "--out", "{w}/a", "--lr", "-1"), "lr"),
    Case("adapt-lr-nan", ("adapt", R, D, "--out", "{w}/a", "--lr", "nan"), "lr"),
    Case("adapt-lr-huge", ("adapt", R, D, "--out", "{w}/a", "--lr", "1e30", "--no-figures"),
         "finite"),
    Case("adapt-no-best", ("adapt", "{w}/run", D, "--out", "{w}/a", "--checkpoint", "best"),
         "best.pt", _run_without_best),
    # train-game: the encoder's minimum checked before training (it trained, failed, and
    # left a run directory of settings.json and metrics.csv without a model)
    Case("train-game-encoder-few-episodes", ("train-game", "{w}/few.h5", "--out", "{w}/g",
                                             "--epochs", "1", "--no-progress"),
         "--no-encoder", _two_train_episodes),
    # infer: a negative noise or a missing fraction above 1 ran; --out replaced the data
    # set with the estimates' JSON, and a missing folder was found after the fit
    Case("infer-noise-negative", ("infer", D, "--noise", "-1"), "--noise"),
    Case("infer-missing-above-1", ("infer", D, "--missing", "1.5"), "--missing"),
    Case("infer-out-is-data", ("infer", "{w}/d.h5", "--steps", "1", "--out", "{w}/d.h5"),
         "also an input", _copy_data),
    Case("infer-out-missing-folder", ("infer", D, "--steps", "1", "--out",
                                      "{w}/nodir/x.json"), "does not exist"),
    # plot run: a missing run directory was created, a file gave "[Errno 17] File exists"
    Case("plot-run-missing", ("plot", "run", "{w}/nowhere"), "no run directory"),
    Case("plot-run-file", ("plot", "run", "{w}/file"), "is a file", _file("file")),
    Case("plot-run-out-file", ("plot", "run", R, "--out", "{w}/file"), "not a folder",
         _file("file")),
    # bench
    Case("bench-device", ("bench", "solver", "--device", "bogus"), "device"),
    # already handled: they stay handled
    Case("train-missing-data", ("train", "{w}/missing.h5", "--out", "{w}/r"), "missing.h5"),
    Case("info-missing", ("info", "{w}/missing.h5"), "missing.h5"),
    Case("generate-exists", (*GEN, "--out", "{w}/x.h5"), "exists", _file("x.h5")),
]


def _check_case(case: Case, assets: dict[str, Path], tmp_path: Path,
                capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    w.mkdir()
    if case.setup is not None:
        case.setup(w, assets)
    before = _snapshot(w)
    before_assets = _snapshot(assets["data"].parent)
    subs = {"{w}": str(w), "{data}": str(assets["data"]), "{npz}": str(assets["npz"]),
            "{run}": str(assets["run"])}
    argv = []
    for a in case.argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        argv.append(a)
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:  # argument parsing
        rc = int(e.code or 0)
    out, err = capsys.readouterr()
    assert rc != 0, f"exit 0 for {argv}\n{out}"
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert case.needle.lower() in lines[0].lower(), lines[0]
    assert _snapshot(w) == before, "the command left or changed files"
    assert _snapshot(assets["data"].parent) == before_assets


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_touches_nothing(
    case: Case, assets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _check_case(case, assets, tmp_path, capsys)


def _default_sigint() -> None:
    # A suite started in the background of a non-interactive shell inherits SIGINT
    # ignored, and Python then never raises KeyboardInterrupt: the child gets the
    # default disposition, as a command started from a terminal has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _spawn(args: list[str], cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "madg.cli.main", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interruption_is_clean(sig: int, code: int, tmp_path: Path) -> None:
    """An interrupted generation prints one line, exits 128 + signal, leaves no file."""
    proc = _spawn(["generate", "--scenario", "crossing", "--episodes", "3000", "--seed", "0",
                   "--batch-size", "50", "--out", str(tmp_path / "big.h5")], tmp_path)
    # Signal once the generation is under way (its first progress line), not while the
    # interpreter is still importing torch: a fixed sleep raced on a loaded machine.
    first: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    threading.Thread(target=lambda: first.put(proc.stdout.readline()), daemon=True).start()
    try:
        assert first.get(timeout=300), "no progress line"
    except queue.Empty:
        proc.kill()
        pytest.fail("the generation printed no progress within 300 s")
    time.sleep(2.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())


def test_resume_with_another_thread_count(assets: dict[str, Path], tmp_path: Path) -> None:
    """The data check of --resume does not depend on the thread count."""
    run = tmp_path / "run"
    base = ["train", str(assets["data"]), "--out", str(run), "--preset", "quick",
            "--no-progress", "--no-figures"]
    assert main([*base, "--epochs", "2", "--threads", "1"]) == 0
    torch.set_num_threads(2)
    assert main(["train", str(assets["data"]), "--out", str(run), "--resume",
                 "--no-progress"]) == 0


# ---- the study's commands (madg evaluate, madg run) ---------------------------------------
# Kept apart: src/madg/evaluate and src/madg/cli/evaluate_commands.py are another stage's;
# the same checks apply.

STUDY_CASES = [
    Case("evaluate-adapt-steps", ("evaluate", R, D, "--adapt-steps", "-1"), "adapt"),
    Case("evaluate-radius", ("evaluate", R, D, "--radius", "-1"), "--radius"),
    Case("evaluate-out-exists", ("evaluate", R, D, "--out", "{w}/ev.json"), "exists",
         _file("ev.json", "{}")),
    Case("evaluate-out-unwritable", ("evaluate", R, D, "--out", "{w}/file/ev.json"), "file",
         _file("file")),
    # --out onto the data set or a checkpoint (--overwrite replaced them with the JSON),
    # or in a missing folder (found only after the whole evaluation)
    Case("evaluate-out-is-data", ("evaluate", R, "{w}/d.h5", "--methods", "constant_velocity",
                                  "--out", "{w}/d.h5", "--overwrite"), "also an input",
         _copy_data),
    Case("evaluate-out-is-checkpoint", ("evaluate", "{w}/run", D, "--methods",
                                        "constant_velocity", "--out", "{w}/run/best.pt",
                                        "--overwrite"), "also an input", _run_copy),
    Case("evaluate-out-missing-folder", ("evaluate", R, D, "--methods", "constant_velocity",
                                         "--out", "{w}/nodir/ev.json"), "does not exist"),
    Case("run-episodes-0", ("run", "--episodes", "0", "--out", "{w}/rep"), "episodes"),
    Case("run-seeds-0", ("run", "--seeds", "0", "--out", "{w}/rep"), "seeds"),
    Case("run-ablation", ("run", "--ablations", "bogus", "--out", "{w}/rep"), "bogus"),
    Case("run-baseline", ("run", "--baselines", "bogus", "--out", "{w}/rep"), "bogus"),
    Case("run-workers", ("run", "--workers", "-1", "--out", "{w}/rep"), "workers"),
    Case("run-out-file", ("run", "--out", "{w}/file"), "file", _file("file")),
    Case("run-config-type", ("run", "--config", "{w}/study.json", "--out", "{w}/rep"),
         "episodes", _bad_study),
    Case("run-device", ("run", "--device", "bogus", "--out", "{w}/rep"), "device"),
]


@pytest.mark.parametrize("case", STUDY_CASES, ids=[c.id for c in STUDY_CASES])
def test_study_bad_input_is_one_line_and_touches_nothing(
    case: Case, assets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _check_case(case, assets, tmp_path, capsys)
