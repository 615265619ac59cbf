"""Cost growth with the number of agents N: whole solves and one LQ backward pass.

For N = 2, 3, 4, 6, 8 unicycles (the solver benchmark's games: the crossing, more agents
on a circle), times (median of ``--runs``) one batched solve of ``--batch`` games and one
LQ backward pass (``solve_lq_game``, the compiled kernel on the CPU) of their expansion at
the zero-control rollout, and fits the exponent p of time ~ N^p by least squares in
log-log. One JSON line per N, then one with the fitted exponents and the load average.
Usage:

    .venv/bin/python benchmarks/bench_scaling.py [--batch 50] [--runs 3] [--agents 2 3 4 6 8]
        [--lq-only] [--cpu]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch

from madg.solve import kernels
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.expand import expand_game
from madg.solve.ilq import SolverSettings, solve_game
from madg.solve.lq import solve_lq_game

CLOCK = time.perf_counter
"""The clock of :func:`_median_time` (``--cpu``: the process's CPU time, which a loaded
machine's preemption does not inflate)."""


def _median_time(fn: Callable[[], object], runs: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        t0 = CLOCK()
        fn()
        times.append(CLOCK() - t0)
    return statistics.median(times)


def _slope(ns: list[int], ts: list[float]) -> float:
    xs, ys = [math.log(n) for n in ns], [math.log(t) for t in ts]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    cov = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
    return cov / sum((x - mx) ** 2 for x in xs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=50)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--agents", type=int, nargs="*", default=[2, 3, 4, 6, 8])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--lq-only", action="store_true",
                    help="time only the LQ pass and the fused candidate evaluation")
    ap.add_argument("--cpu", action="store_true", help="CPU seconds instead of wall seconds")
    args = ap.parse_args()
    global CLOCK
    if args.cpu:
        CLOCK = time.process_time
    torch.set_num_threads(args.threads)
    settings = SolverSettings()
    ns, solve_ms, lq_ms, iter_ms, fused_ms = [], [], [], [], []
    for n_agents in args.agents:
        game, x0 = crossing_benchmark_game(n_agents, args.batch, 60, 0)
        u = x0.new_zeros(args.batch, game.horizon, game.control_dim)
        with torch.no_grad():
            x = game.rollout(x0, u)
            lq, _ = expand_game(game, x, u, True, settings.control_regularization)

            lq_pass = partial(solve_lq_game, lq, settings.temperature, check=False,
                              keep_values=False, covariance=False)
            t_lq = _median_time(lq_pass, args.runs)
            # One fused candidate evaluation (rollout, expansion, LQ pass) of every game
            # at the zero-control nominal, as a line-search round runs it.
            plan = kernels.FusedPlan.build(game, x0, True, settings.control_regularization,
                                           settings.divergence_threshold, 0)
            t_fused = math.nan
            if plan is not None:
                b, M, n = args.batch, game.control_dim, game.state_dim
                evaluate = partial(plan.evaluate, x, u, x0.new_zeros(b, game.horizon, M, n + 1),
                                   torch.arange(b), x0.new_zeros(b), x0.new_zeros(b))
                t_fused = _median_time(evaluate, args.runs)
            if args.lq_only:
                print(json.dumps({"agents": n_agents, "batch": args.batch,
                                  "lq_pass_ms_per_game": 1e3 * t_lq / args.batch,
                                  "fused_ms_per_game": 1e3 * t_fused / args.batch,
                                  "load_average_1min": round(os.getloadavg()[0], 2)}))
                ns.append(n_agents)
                lq_ms.append(1e3 * t_lq / args.batch)
                fused_ms.append(1e3 * t_fused / args.batch)
                continue
            sol = solve_game(game, x0, settings)
            t_solve = _median_time(partial(solve_game, game, x0, settings), args.runs)
        iters = float(sol.iterations.double().mean())
        row = {
            "agents": n_agents, "batch": args.batch,
            "solve_ms_per_game": 1e3 * t_solve / args.batch,
            "lq_pass_ms_per_game": 1e3 * t_lq / args.batch,
            "iterations_mean": iters,
            "solve_ms_per_game_iteration": 1e3 * t_solve / args.batch / iters,
            "converged_fraction": float(sol.converged.double().mean()),
            "load_average_1min": round(os.getloadavg()[0], 2),
        }
        print(json.dumps(row), flush=True)
        ns.append(n_agents)
        solve_ms.append(row["solve_ms_per_game"])
        lq_ms.append(row["lq_pass_ms_per_game"])
        iter_ms.append(row["solve_ms_per_game_iteration"])
    if len(ns) >= 2 and args.lq_only:
        print(json.dumps({"exponent_lq_pass": round(_slope(ns, lq_ms), 2),
                          "exponent_fused": round(_slope(ns, fused_ms), 2),
                          "load_average_1min": round(os.getloadavg()[0], 2)}))
    elif len(ns) >= 2:
        print(json.dumps({
            "exponent_solve": round(_slope(ns, solve_ms), 2),
            "exponent_lq_pass": round(_slope(ns, lq_ms), 2),
            "exponent_solve_per_iteration": round(_slope(ns, iter_ms), 2),
            "load_average_1min": round(os.getloadavg()[0], 2),
        }), flush=True)


if __name__ == "__main__":
    main()
