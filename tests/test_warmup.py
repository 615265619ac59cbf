"""`madg warmup`: the serial build's two halves and the parallel build, in this process
one after the other or in child processes side by side."""

from __future__ import annotations

import sys

import pytest

import madg.solve.warmup as warmup
from madg.errors import InvalidValueError, SolverError


def _record(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, str | None]]:
    calls: list[tuple[int, str | None]] = []
    monkeypatch.setattr(warmup, "warm_kernels",
                        lambda threads, part=None: calls.append((threads, part)))
    return calls


def test_one_process_warms_each_task_once(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _record(monkeypatch)
    lines: list[str] = []
    warmup.warm_builds(parallel=True, processes=1, report=lines.append)
    assert calls == [(2, None), (1, "alone"), (1, "blocks")]
    assert [line.split(",")[0].split(" ...")[0] for line in lines[::2]] == [
        "parallel build", "serial build", "serial build"]
    assert all("ready in" in line for line in lines[1::2])
    calls.clear()
    warmup.warm_builds(parallel=False, processes=1, report=lines.append)
    assert calls == [(1, "alone"), (1, "blocks")]


@pytest.mark.parametrize(("cores", "parallel"), [(1, False), (2, False), (3, True), (8, True)])
def test_the_parallel_build_by_default_where_cores_are_spare(
        monkeypatch: pytest.MonkeyPatch, cores: int, parallel: bool) -> None:
    calls = _record(monkeypatch)
    monkeypatch.setattr(warmup, "usable_cores", lambda: cores)
    warmup.warm_builds(processes=1, report=lambda line: None)
    assert ((2, None) in calls) == parallel
    assert calls[-2:] == [(1, "alone"), (1, "blocks")]


def test_children_run_each_task(monkeypatch: pytest.MonkeyPatch) -> None:
    """Real child processes (each a python that records its task), two at a time."""
    argv: list[list[str]] = []
    real = warmup._child_argv

    def child(task: tuple[int, str | None]) -> list[str]:
        argv.append(real(task))  # the real command line, kept to check
        return [sys.executable, "-c", "pass"]

    monkeypatch.setattr(warmup, "_child_argv", child)
    lines: list[str] = []
    warmup.warm_builds(parallel=True, processes=2, report=lines.append)
    assert [a[-1] for a in argv] == [
        "from madg.solve.warmup import warm_kernels; warm_kernels(2, None)",
        "from madg.solve.warmup import warm_kernels; warm_kernels(1, 'alone')",
        "from madg.solve.warmup import warm_kernels; warm_kernels(1, 'blocks')"]
    assert lines[0].endswith("2 processes at a time ...")
    assert sorted(line.split(" ready")[0] for line in lines[1:-1]) == [
        "parallel build", "serial build, alone", "serial build, blocks"]
    assert lines[-1].startswith("ready in")


def test_a_real_child_loads_its_half(monkeypatch: pytest.MonkeyPatch) -> None:
    """The serial halves in real children (they load what setup.sh compiled)."""
    lines: list[str] = []
    warmup.warm_builds(parallel=False, processes=2, report=lines.append)
    assert lines[-1].startswith("ready in")


def test_a_failing_child_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(warmup.sys, "executable", "false")  # exits 1 whatever it is given
    with pytest.raises(SolverError, match="warm-up of the serial build, alone .* exited with 1"):
        warmup.warm_builds(parallel=False, processes=2, report=lambda line: None)


def test_bad_arguments() -> None:
    with pytest.raises(InvalidValueError, match="processes >= 1"):
        warmup.warm_builds(processes=0)
    with pytest.raises(InvalidValueError, match="unknown warm-up part"):
        warmup.warm_kernels(1, "everything")
