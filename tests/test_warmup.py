"""`madg warmup`: both builds, one after the other or side by side in two processes."""

from __future__ import annotations

import pytest

import madg.solve.warmup as warmup
from madg.errors import SolverError


def test_one_after_the_other_warms_each_build_once(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(warmup, "warm_kernels", calls.append)
    lines: list[str] = []
    warmup.warm_builds(parallel=True, side_by_side=False, report=lines.append)
    assert calls == [1, 2]
    assert [line.split()[0] for line in lines] == ["serial", "serial", "parallel", "parallel"]
    calls.clear()
    warmup.warm_builds(parallel=False, side_by_side=True, report=lines.append)
    assert calls == [1]  # no parallel build: nothing to put beside the serial one


def test_side_by_side_runs_the_serial_build_in_a_child(monkeypatch: pytest.MonkeyPatch) -> None:
    """The parallel build here (stubbed), the serial one in a real child process, which
    loads the kernels setup.sh compiled (or compiles them)."""
    calls: list[int] = []
    monkeypatch.setattr(warmup, "warm_kernels", calls.append)
    lines: list[str] = []
    warmup.warm_builds(parallel=True, side_by_side=True, report=lines.append)
    assert calls == [2]
    assert lines[-1].startswith("serial and parallel builds ready in")


def test_a_failing_child_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(warmup, "warm_kernels", lambda threads: None)
    monkeypatch.setattr(warmup.sys, "executable", "false")  # exits 1 whatever it is given
    with pytest.raises(SolverError, match="serial build's warm-up .* exited with 1"):
        warmup.warm_builds(parallel=True, side_by_side=True, report=lambda line: None)
