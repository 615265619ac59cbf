"""Benchmark: the gradient of B crossing equilibria (implicit differentiation) against
their forward solve. Usage: python benchmarks/bench_gradient.py [--batch 500] [--runs 3]

Times (median of runs, wall clock and CPU time of the process, which on a shared machine
is what a quiet one's wall clock would be): the plain forward solve (compiled CPU path),
the differentiable solve and its backward pass (the adjoint iterations and the pull-back
to weights and x0) for the loss sum(states). ``--reference`` takes the torch reference
backward (VJPs through the torch step F) instead of the compiled adjoint."""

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
    ap.add_argument("--reference", action="store_true", help="the torch reference backward")
    ap.add_argument("--seed", type=int, default=0, help="the games' seed")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    game, x0 = crossing_benchmark_game(batch=a.batch, seed=a.seed)
    settings = SolverSettings()
    solve_game(game, x0, settings)  # warm-up (kernel load)
    adj = AdjointSettings(iterations=a.adjoint_iterations, policies=a.policies,
                          compiled=not a.reference)
    fwd, dfwd, bwd, its = [], [], [], []
    cfwd, cdfwd, cbwd = [], [], []
    for _ in range(a.runs):
        t, c = time.perf_counter(), time.process_time()
        sol = solve_game(game, x0, settings)
        fwd.append(time.perf_counter() - t)
        cfwd.append(time.process_time() - c)
        w = game.params[0]["weights"].clone().requires_grad_(True)
        x = x0.clone().requires_grad_(True)
        g = game.with_params([{**game.params[0], "weights": w}, *game.params[1:]])
        t, c = time.perf_counter(), time.process_time()
        dsol = solve_game_differentiable(g, x, settings, adjoint=adj)
        dfwd.append(time.perf_counter() - t)
        cdfwd.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        dsol.states.sum().backward()
        bwd.append(time.perf_counter() - t)
        cbwd.append(time.process_time() - c)
        its.append(int(sol.iterations.median()))
    out = {
        "batch": a.batch, "threads": a.threads, "policies": a.policies,
        "adjoint_iterations": a.adjoint_iterations,
        "forward_s": statistics.median(fwd),
        "differentiable_forward_s": statistics.median(dfwd),
        "backward_s": statistics.median(bwd),
        "gradient_over_forward": (statistics.median(dfwd) + statistics.median(bwd))
        / statistics.median(fwd),
        "cpu_forward_s": statistics.median(cfwd),
        "cpu_differentiable_forward_s": statistics.median(cdfwd),
        "cpu_backward_s": statistics.median(cbwd),
        "cpu_gradient_over_forward": (statistics.median(cdfwd) + statistics.median(cbwd))
        / statistics.median(cfwd),
        "reference": a.reference,
        "weights_grad_sum": float(w.grad.sum()), "x0_grad_sum": float(x.grad.sum()),
        "converged": float(sol.converged.double().mean()),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
