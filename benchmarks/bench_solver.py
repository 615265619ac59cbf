"""Solver benchmark: batched ECE solves of random unicycle crossing games.

Runs ``madg bench solver`` for the issue's configurations and prints one JSON line per
configuration (median of several runs). Usage:

    .venv/bin/python benchmarks/bench_solver.py [--quick]
"""

from __future__ import annotations

import json
import sys

from madg.solve.benchmark import run_solver_benchmark

CONFIGS = [
    {"agents": 2, "batch": 1},
    {"agents": 2, "batch": 500},
    {"agents": 3, "batch": 500},
    {"agents": 4, "batch": 500},
    {"agents": 8, "batch": 100},
]


def main() -> None:
    quick = "--quick" in sys.argv
    for cfg in CONFIGS:
        batch = min(cfg["batch"], 20) if quick else cfg["batch"]
        res = run_solver_benchmark(agents=cfg["agents"], batch=batch, horizon=60,
                                   runs=2 if quick else 5)
        print(json.dumps(res.as_dict()), flush=True)


if __name__ == "__main__":
    main()
