"""Compile the solver's kernels ahead of use (``madg warmup``, ``scripts/setup.sh``).

numba compiles each kernel on its first call and caches it beside its source; solving
tiny games of every built-in model and feature reaches every kernel once (the fused
candidate evaluation that solves use, and the separate kernels of the expansion, the LQ
pass and the rollout that other callers use), so the user's first real command loads
them instead of compiling them. Each game is solved alone and in a batch of four, so both
builds of the fused evaluation (one game a block, several) are reached; with one thread,
the implicit gradient of a tiny solve of each size reaches the adjoint kernels.

numba compiles on one core, and each kernel's serial and parallel builds are separate
functions with cache entries of their own, so :func:`warm_builds` compiles in child
processes side by side: the serial build in two halves (games alone; blocks of games),
which share little (the LQ pass's kernel), and the parallel build where there are cores
to spare for it. On the 2-core host, caches cold: the serial halves in 53 s, where
both builds took 60-75 s side by side (BENCHMARKS.md, twenty-first session).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import torch
from torch import Tensor

from madg.errors import InvalidValueError, SolverError
from madg.game.game import Game
from madg.game.library import maxent_madg_game, navigation_game
from madg.solve.expand import expand_and_solve
from madg.solve.ilq import SolverSettings, rollout, solve_game

PARTS = ("alone", "blocks")
"""The serial build's two halves, compiled in processes of their own by
:func:`warm_builds`: games alone (the one-lane builds of the fused evaluation and of the
adjoint, and the separate kernels of the expansion, the LQ pass and the rollout, whose
builds do not depend on the block size) and blocks of games (the block builds). Cold
caches on the 2-core host: about 46 and 49 s; they share only the LQ pass's kernel,
which the adjoint's recording uses."""


def warm_kernels(threads: int = 1, part: str | None = None) -> None:
    """Solve two tiny games (unicycles with the MaxEnt-MADG costs; double integrators
    with the paper's costs and a control effort) with ``threads`` kernel threads (1:
    the serial build; more: the parallel one), alone and in blocks of four, and take the
    implicit gradient of a tiny solve of each size (the LQ adjoint and the rollout's
    adjoint, which `madg infer`'s path loss runs serially). ``part`` (one of
    :data:`PARTS`; None: both) limits the serial build to one half. The parallel build
    takes blocks only (a block of one game takes the serial build whatever the thread
    count), without gradients: their parallel builds, which only a library caller's
    gradient on several threads uses, compile on first use (about 27 s more here)."""
    if part is not None and part not in PARTS:
        raise InvalidValueError(f"unknown warm-up part {part!r}; choose from {', '.join(PARTS)}")
    settings = SolverSettings(max_iterations=3)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)  # a solve runs its kernels on torch's thread count
    try:
        if threads > 1:
            _solve_tiny(settings, 4, separate=True)
            return
        # The separate kernels go with the games alone: that balances the halves.
        if part in (None, "alone"):
            _solve_tiny(settings, 1, separate=True)
            _gradient_tiny(settings, 1)
        if part in (None, "blocks"):
            _solve_tiny(settings, 4, separate=False)
            _gradient_tiny(settings, 4)
    finally:
        torch.set_num_threads(before)


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


Task = tuple[int, str | None]
"""A warm-up task: the kernel threads (1: the serial build) and the part (PARTS)."""


def warm_tasks(parallel: bool) -> list[Task]:
    """The serial build's two halves, and the parallel build (first: the longest) when
    ``parallel``."""
    return ([(2, None)] if parallel else []) + [(1, part) for part in PARTS]


def _label(task: Task) -> str:
    threads, part = task
    return "parallel build" if threads > 1 else f"serial build, {part}"


def _child_argv(task: Task) -> list[str]:
    threads, part = task
    return [sys.executable, "-c",
            f"from madg.solve.warmup import warm_kernels; warm_kernels({threads}, {part!r})"]


def warm_builds(parallel: bool | None = None, processes: int | None = None,
                report: Callable[[str], None] = print) -> None:
    """Warm the serial build (its two halves, :data:`PARTS`) and, where ``parallel``,
    the parallel one. ``parallel=None``: where three cores or more are usable, so that
    it compiles beside the serial halves (`madg run`, the tests and the CLI's solves on
    one thread use the serial build only; the parallel one otherwise compiles on its
    first use by a solve on two threads or more). The tasks run in child processes,
    ``processes`` at a time (None: the usable cores; numba compiles on one core), or in
    this one, one after the other, where that is 1. ``report`` gets one line as the
    warm-up starts and as each task is ready. Raises SolverError naming a child's task
    when it fails."""
    cores = usable_cores()
    tasks = warm_tasks(cores >= 3 if parallel is None else parallel)
    if processes is not None and processes < 1:
        raise InvalidValueError(f"the warm-up needs processes >= 1, got {processes}")
    at_once = min(len(tasks), cores if processes is None else processes)
    t0 = time.perf_counter()
    if at_once == 1:
        for task in tasks:
            report(f"{_label(task)} ...")
            t = time.perf_counter()
            warm_kernels(*task)
            report(f"{_label(task)} ready in {time.perf_counter() - t:.1f} s")
        return
    report(f"{'; '.join(_label(t) for t in tasks)}: {at_once} processes at a time ...")
    pending = list(tasks)
    running: dict[subprocess.Popen[bytes], Task] = {}
    try:
        while pending or running:
            while pending and len(running) < at_once:
                task = pending.pop(0)
                running[subprocess.Popen(_child_argv(task))] = task
            done = [child for child in running if child.poll() is not None]
            if not done:
                time.sleep(0.05)
            for child in done:
                task = running.pop(child)
                if child.returncode != 0:
                    raise SolverError(f"the warm-up of the {_label(task)} (a child process) "
                                      f"exited with {child.returncode}")
                report(f"{_label(task)} ready at {time.perf_counter() - t0:.1f} s")
    finally:
        for child in running:  # a failed task or an interrupt: stop the others
            child.kill()
            child.wait()
    report(f"ready in {time.perf_counter() - t0:.1f} s")


def _gradient_tiny(settings: SolverSettings, copies: int) -> None:
    """The implicit gradient of ``copies`` crossing games (1: the adjoint's one-lane
    build; more: its blocks of games)."""
    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.implicit import solve_game_differentiable

    game, x0 = crossing_benchmark_game(batch=copies, horizon=5)
    x = x0.clone().requires_grad_(True)
    solve_game_differentiable(game, x, settings).states.sum().backward()


def _tiny_games(copies: int) -> list[tuple[Game, Tensor]]:
    """The two tiny games (unicycles, double integrators), ``copies`` of each."""
    x0 = torch.tensor([[-4.0, 0.0, 1.33, 0.0, 0.0, -4.0, 1.33, 1.57]],
                      dtype=torch.float64).repeat(copies, 1)
    goals = torch.tensor([[[4.0, 0.0], [0.0, 4.0]]], dtype=torch.float64)
    weights = torch.tensor([[[1.0, 0.5, 0.2], [1.0, 0.5, 0.2]]], dtype=torch.float64)
    nav = navigation_game(goals.repeat(copies, 1, 1), weights.repeat(copies, 1, 1),
                          horizon=5, control_effort=0.1)
    xd = torch.tensor([[-4.0, 0.0, 0.0, 0.0, 0.0, -4.0, 0.0, 0.0]],
                      dtype=torch.float64).repeat(copies, 1)
    return [(maxent_madg_game(x0, horizon=5), x0), (nav, xd)]


def _solve_tiny(settings: SolverSettings, copies: int, separate: bool) -> None:
    """Each game as ``copies`` copies (one: the one-lane build of the fused kernel, the
    serial one; more: blocks of games side by side); ``separate``: also blocks of four
    through the separate kernels (their builds do not depend on the block size)."""
    games = _tiny_games(copies)
    with torch.no_grad():
        for game, x0 in games:
            solve_game(game, x0, settings)
        if separate:
            for game, x0 in games if copies == 4 else _tiny_games(4):
                _separate_kernels(game, x0, settings)


def _separate_kernels(game: Game, x0: Tensor, settings: SolverSettings) -> None:
    """One expansion, LQ pass and closed-loop rollout through the separate kernels."""
    b = x0.shape[0]
    u = x0.new_zeros(b, game.horizon, game.control_dim)
    x = game.rollout(x0, u)
    sol, _, _ = expand_and_solve(game, x, u, x0.new_zeros(b), settings)
    rollout(game, x0, x, u, sol.P, sol.a, x0.new_ones(b))
