"""Benchmark: `madg infer` on a crossing data set's test split at several k.

Usage: python benchmarks/bench_infer.py DATA [--ks 5 10 20 30] [--prior auto|empirical|none]
[--starts S] [--steps N] [--repeats R] [--positions] [--split test]
(generate DATA with `madg generate --scenario crossing --episodes 500 --seed 0 --out
DATA`). Prints one JSON line per (k, repeat): the command's --json summary with the
1-minute load average before and after the run, the process's CPU seconds, and the
settings. Equal budgets: the same starts x steps for every prior."""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20, 30])
    ap.add_argument("--positions", action="store_true")
    ap.add_argument("--prior", default="auto", choices=["auto", "empirical", "none"])
    ap.add_argument("--steps", type=int, default=32)
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--optimizer", default="bfgs", choices=["bfgs", "adam"])
    ap.add_argument("--split", default="test")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for k in a.ks:
        for r in range(a.repeats):
            # One process per run, so every figure includes loading and the one-time costs.
            args = [sys.executable, "-m", "madg.cli.main", "infer", a.data, "--observed", str(k),
                    "--split", a.split, "--json", "--steps", str(a.steps), "--starts",
                    str(a.starts), "--prior", a.prior, "--optimizer", a.optimizer,
                    "--seed", str(a.seed)]
            if a.positions:
                args.append("--positions")
            before = os.getloadavg()[0]
            cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out = subprocess.run(args, check=True, capture_output=True, text=True).stdout
            cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            line = json.loads(out.strip().splitlines()[-1])
            line.update(repeat=r, load_before=before, load_after=os.getloadavg()[0],
                        cpu_seconds=(cpu1.ru_utime - cpu0.ru_utime)
                        + (cpu1.ru_stime - cpu0.ru_stime),
                        optimizer=a.optimizer, split=a.split)
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
