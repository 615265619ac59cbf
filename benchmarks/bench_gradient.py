"""Benchmark: the gradient of B crossing equilibria (implicit differentiation) against
their forward solve. Usage: python benchmarks/bench_gradient.py [--batch 500] [--runs 3]
[--adjoint METHOD:TOL:ITERS ...]

Times (median of runs, wall clock and CPU time of the process, which on a shared machine
is what a quiet one's wall clock would be): the plain forward solve (compiled CPU path),
then for each adjoint configuration the differentiable solve and its backward pass (the
adjoint solve and the pull-back to weights and x0) for the loss sum(states). Each run
times the forward and every configuration one after the other, so their ratios are side
by side under the same load. A configuration is METHOD:TOLERANCE:ITERATIONS, METHOD
``gmres`` or ``fixed_point`` (e.g. ``gmres:1e-9:100``, ``fixed_point:1e-12:30``); the
default is the default AdjointSettings. Prints one JSON line per configuration, with the
products (vector-Jacobian products through F), the largest relative residual and the
gradient sums. ``--reference`` takes the torch reference backward (VJPs through the torch
step F) instead of the compiled adjoint."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from madg.solve import SolverSettings, solve_game
from madg.solve.benchmark import crossing_benchmark_game
from madg.solve.implicit import AdjointSettings, AdjointStats, solve_game_differentiable


def _config(spec: str, a: argparse.Namespace) -> AdjointSettings:
    base = AdjointSettings(policies=a.policies, compiled=not a.reference)
    if spec == "default":
        return base
    method, tol, its = spec.split(":")
    return AdjointSettings(method=method, tolerance=float(tol), iterations=int(its),
                           policies=a.policies, compiled=not a.reference)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--policies", action="store_true", help="also differentiate the gains")
    ap.add_argument("--adjoint", nargs="+", default=["default"],
                    help="METHOD:TOLERANCE:ITERATIONS configurations, or 'default'")
    ap.add_argument("--adjoint-iterations", type=int, default=None,
                    help="shorthand for --adjoint fixed_point:1e-12:N")
    ap.add_argument("--reference", action="store_true", help="the torch reference backward")
    ap.add_argument("--seed", type=int, default=0, help="the games' seed")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    specs = ([f"fixed_point:1e-12:{a.adjoint_iterations}"] if a.adjoint_iterations is not None
             else a.adjoint)
    configs = [_config(s, a) for s in specs]
    game, x0 = crossing_benchmark_game(batch=a.batch, seed=a.seed)
    settings = SolverSettings()
    solve_game(game, x0, settings)  # warm-up (kernel load)
    fwd, cfwd = [], []
    times: list[dict[str, list[float]]] = [
        {"dfwd": [], "bwd": [], "cdfwd": [], "cbwd": []} for _ in configs]
    last: list[dict[str, object]] = [{} for _ in configs]
    loads = [os.getloadavg()[0]]
    for _ in range(a.runs):
        t, c = time.perf_counter(), time.process_time()
        sol = solve_game(game, x0, settings)
        fwd.append(time.perf_counter() - t)
        cfwd.append(time.process_time() - c)
        for k, adj in enumerate(configs):
            w = game.params[0]["weights"].clone().requires_grad_(True)
            x = x0.clone().requires_grad_(True)
            g = game.with_params([{**game.params[0], "weights": w}, *game.params[1:]])
            stats: list[AdjointStats] = []
            t, c = time.perf_counter(), time.process_time()
            dsol = solve_game_differentiable(g, x, settings, adjoint=adj, stats=stats)
            times[k]["dfwd"].append(time.perf_counter() - t)
            times[k]["cdfwd"].append(time.process_time() - c)
            t, c = time.perf_counter(), time.process_time()
            dsol.states.sum().backward()
            times[k]["bwd"].append(time.perf_counter() - t)
            times[k]["cbwd"].append(time.process_time() - c)
            st = stats[0] if stats else None
            last[k] = {
                "products": st.products if st else 1,
                "products_per_game_median": float(st.products_per_game.double().median())
                if st else 1.0,
                "residual_max": float(st.residual.max()) if st else float("nan"),
                "adjoint_converged": float(st.converged.double().mean()) if st else 0.0,
                "weights_grad_sum": float(w.grad.sum()), "x0_grad_sum": float(x.grad.sum()),
            }
        loads.append(os.getloadavg()[0])
    med = statistics.median
    for k, (spec, adj) in enumerate(zip(specs, configs, strict=True)):
        tk = times[k]
        out = {
            "batch": a.batch, "threads": a.threads, "policies": a.policies,
            "method": adj.method, "tolerance": adj.resolved(SolverSettings()).tolerance,
            "iterations": adj.iterations,
            "spec": spec, **last[k],
            "forward_s": med(fwd),
            "differentiable_forward_s": med(tk["dfwd"]), "backward_s": med(tk["bwd"]),
            "gradient_over_forward": (med(tk["dfwd"]) + med(tk["bwd"])) / med(fwd),
            "cpu_forward_s": med(cfwd),
            "cpu_differentiable_forward_s": med(tk["cdfwd"]), "cpu_backward_s": med(tk["cbwd"]),
            "cpu_gradient_over_forward": (med(tk["cdfwd"]) + med(tk["cbwd"])) / med(cfwd),
            "reference": a.reference, "load_1min": [round(v, 2) for v in loads],
            "converged": float(sol.converged.double().mean()),
        }
        print(json.dumps(out))


if __name__ == "__main__":
    main()
