"""Compile the solver's kernels ahead of use (``madg warmup``, ``scripts/setup.sh``).

numba compiles each kernel on its first call and caches it beside its source; solving
tiny games of every built-in model and feature reaches every kernel once (the fused
candidate evaluation that solves use, and the separate kernels of the expansion, the LQ
pass and the rollout that other callers use), so the user's first real command loads
them instead of compiling them. Each game is solved alone and in a batch of four, so both
builds of the fused evaluation (one game a block, several) are reached; with one thread,
the implicit gradient of a tiny solve reaches the adjoint kernels.

The serial and parallel builds are separate functions with cache entries of their own,
and numba compiles on one core, so :func:`warm_builds` compiles the two side by side in
two processes where the machine has two cores or more (on the 2-core host, caches cold:
70 s against 121 s one after the other, medians of 3 pairs, BENCHMARKS.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import torch
from torch import Tensor

from madg.errors import SolverError
from madg.game.game import Game
from madg.game.library import maxent_madg_game, navigation_game
from madg.solve.expand import expand_and_solve
from madg.solve.ilq import SolverSettings, rollout, solve_game


def warm_kernels(threads: int = 1) -> None:
    """Solve two tiny games (unicycles with the MaxEnt-MADG costs; double integrators
    with the paper's costs and a control effort) with ``threads`` kernel threads (1:
    the serial build; more: the parallel one). With one thread, also the implicit
    gradient of a tiny solve (the LQ adjoint and the rollout's adjoint, which `madg
    infer`'s path loss runs serially); their parallel builds, which only a library
    caller's gradient on several threads uses, compile on first use (about 27 s more
    here)."""
    settings = SolverSettings(max_iterations=3)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)  # a solve runs its kernels on torch's thread count
    try:
        # Blocks of one game take the serial build whatever the thread count: alone
        # they are the serial warm-up's (which may be compiling them beside this one).
        _solve_tiny(settings, (1, 4) if threads == 1 else (4,))
        if threads == 1:
            _gradient_tiny(settings)
    finally:
        torch.set_num_threads(before)


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def warm_builds(parallel: bool = True, side_by_side: bool | None = None,
                report: Callable[[str], None] = print) -> None:
    """Warm the serial build, and the parallel one when ``parallel``. ``side_by_side``
    (None: where there are two cores or more) compiles the serial build in a child
    process while this one compiles the parallel build. ``report`` gets one line as
    each build starts and is ready. Raises SolverError when the child's warm-up fails."""
    if side_by_side is None:
        side_by_side = usable_cores() >= 2
    if not (parallel and side_by_side):
        for threads in (1, 2) if parallel else (1,):
            kind = "parallel" if threads > 1 else "serial"
            report(f"{kind} build ...")
            t0 = time.perf_counter()
            warm_kernels(threads)
            report(f"{kind} build ready in {time.perf_counter() - t0:.1f} s")
        return
    report("serial and parallel builds side by side, in two processes ...")
    t0 = time.perf_counter()
    child = subprocess.Popen(
        [sys.executable, "-c", "from madg.solve.warmup import warm_kernels; warm_kernels(1)"])
    try:
        warm_kernels(2)
    finally:
        code = child.wait()
    if code != 0:
        raise SolverError(f"the serial build's warm-up (a child process) exited with {code}")
    report(f"serial and parallel builds ready in {time.perf_counter() - t0:.1f} s")


def _gradient_tiny(settings: SolverSettings) -> None:
    """The implicit gradient of one crossing game and of four (the adjoint's one-lane
    build and its blocks of games)."""
    from madg.solve.benchmark import crossing_benchmark_game
    from madg.solve.implicit import solve_game_differentiable

    for copies in (1, 4):
        game, x0 = crossing_benchmark_game(batch=copies, horizon=5)
        x = x0.clone().requires_grad_(True)
        solve_game_differentiable(game, x, settings).states.sum().backward()


def _solve_tiny(settings: SolverSettings, batches: tuple[int, ...]) -> None:
    """Each game alone (its candidates take the one-lane build of the fused kernel, the
    serial one), as four copies (blocks of games side by side), or both."""
    for copies in batches:
        x0 = torch.tensor([[-4.0, 0.0, 1.33, 0.0, 0.0, -4.0, 1.33, 1.57]],
                          dtype=torch.float64).repeat(copies, 1)
        with torch.no_grad():
            uni = maxent_madg_game(x0, horizon=5)
            solve_game(uni, x0, settings)
            _separate_kernels(uni, x0, settings)
            goals = torch.tensor([[[4.0, 0.0], [0.0, 4.0]]], dtype=torch.float64)
            weights = torch.tensor([[[1.0, 0.5, 0.2], [1.0, 0.5, 0.2]]], dtype=torch.float64)
            nav = navigation_game(goals.repeat(copies, 1, 1), weights.repeat(copies, 1, 1),
                                  horizon=5, control_effort=0.1)
            xd = torch.tensor([[-4.0, 0.0, 0.0, 0.0, 0.0, -4.0, 0.0, 0.0]],
                              dtype=torch.float64).repeat(copies, 1)
            solve_game(nav, xd, settings)
            _separate_kernels(nav, xd, settings)


def _separate_kernels(game: Game, x0: Tensor, settings: SolverSettings) -> None:
    """One expansion, LQ pass and closed-loop rollout through the separate kernels."""
    b = x0.shape[0]
    u = x0.new_zeros(b, game.horizon, game.control_dim)
    x = game.rollout(x0, u)
    sol, _, _ = expand_and_solve(game, x, u, x0.new_zeros(b), settings)
    rollout(game, x0, x, u, sol.P, sol.a, x0.new_ones(b))
