"""Benchmark: the gradient of B crossing equilibria (implicit differentiation) against
their forward solve. Usage: python benchmarks/bench_gradient.py [--batch 500] [--runs 3]

Times (median of runs, wall clock): the plain forward solve (compiled CPU path), the
differentiable solve (forward + one torch iLQ step F + policies) and its backward pass
(the adjoint iterations and the pull-back to weights and x0) for the loss sum(states)."""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from madg.solve import SolverSettings, solve_game
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.implicit import AdjointSettings, solve_game_differentiable


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--policies", action="store_true", help="also differentiate the gains")
    ap.add_argument("--adjoint-iterations", type=int, default=30)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    game, x0 = crossing_benchmark_game(batch=a.batch)
    settings = SolverSettings()
    solve_game(game, x0, settings)  # warm-up (kernel load)
    fwd, dfwd, bwd, its = [], [], [], []
    for _ in range(a.runs):
        t = time.perf_counter()
        sol = solve_game(game, x0, settings)
        fwd.append(time.perf_counter() - t)
        w = game.params[0]["weights"].clone().requires_grad_(True)
        x = x0.clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w}, *game.params[1:]])
        t = time.perf_counter()
        dsol = solve_game_differentiable(g, x, settings,
                                         adjoint=AdjointSettings(iterations=a.adjoint_iterations,
                                                                 policies=a.policies))
        dfwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        dsol.states.sum().backward()
        bwd.append(time.perf_counter() - t)
        its.append(int(sol.iterations.median()))
    out = {
        "batch": a.batch, "threads": a.threads, "policies": a.policies,
        "adjoint_iterations": a.adjoint_iterations,
        "forward_s": statistics.median(fwd),
        "differentiable_forward_s": statistics.median(dfwd),
        "backward_s": statistics.median(bwd),
        "gradient_over_forward": (statistics.median(dfwd) + statistics.median(bwd))
        / statistics.median(fwd),
        "converged": float(sol.converged.double().mean()),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
