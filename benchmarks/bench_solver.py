"""Solver benchmark: batched ECE solves of random unicycle crossing games.

Runs ``madg bench solver``'s measurement for the issue's configurations (2, 4 and 8 agents, one
game alone and a batch; 3 agents) and prints one JSON line per configuration
(median of several runs after a warm-up; ``total_s_min`` is the fastest run), with the
1-minute load average next to it (other work on the machine inflates wall times).
Usage:

    .venv/bin/python benchmarks/bench_solver.py [--quick] [--threads 1] [--runs 5]
        [--agents 8] [--merit l2] [--watchdog-after 3]

(The defaults are the solver's: ``merit="auto"``, the max merit for two agents and the
l2 merit with watchdog steps after 3 for three or more; ``--merit max --watchdog-after
0`` gives the solver as it was before the ninth session.)
"""

from __future__ import annotations

import argparse
import json
import os

import torch

from madg.solve.benchmark import run_solver_benchmark
from madg.solve.solution import SolverSettings

CONFIGS = [
    {"agents": 2, "batch": 1},
    {"agents": 2, "batch": 500},
    {"agents": 3, "batch": 500},
    {"agents": 4, "batch": 1},
    {"agents": 4, "batch": 500},
    {"agents": 8, "batch": 1},
    {"agents": 8, "batch": 100},
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batches of at most 20, 2 runs")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: default)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--agents", type=int, nargs="*", default=None, help="only these counts")
    ap.add_argument("--merit", choices=("auto", "max", "l2"), default="auto",
                    help="SolverSettings.merit (the line search's merit)")
    ap.add_argument("--watchdog-after", type=int, default=None,
                    help="SolverSettings.watchdog_after (default: the solver's)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random games")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    for cfg in CONFIGS:
        if args.agents and cfg["agents"] not in args.agents:
            continue
        batch = min(cfg["batch"], 20) if args.quick else cfg["batch"]
        settings = SolverSettings(merit=args.merit, watchdog_after=args.watchdog_after)
        res = run_solver_benchmark(agents=cfg["agents"], batch=batch, horizon=60,
                                   runs=2 if args.quick else args.runs, seed=args.seed,
                                   settings=settings)
        row = res.as_dict()
        row["merit"], row["watchdog_after"] = args.merit, args.watchdog_after
        row["load_average_1min"] = round(os.getloadavg()[0], 2)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
