"""Benchmark: `madg infer` on a crossing data set's test split at several k.

Usage: python benchmarks/bench_infer.py DATA [--ks 5 10 20 30] [--positions]
(generate DATA with `madg generate --scenario crossing --episodes 500 --seed 0 --out
DATA`). Prints one JSON line per k (the command's --json summary)."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

from madg.cli.main import main as madg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20, 30])
    ap.add_argument("--positions", action="store_true")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--goal-prior", action="store_true")
    ap.add_argument("--starts", type=int, default=4)
    a = ap.parse_args()
    for k in a.ks:
        buf = io.StringIO()
        args = ["infer", a.data, "--observed", str(k), "--split", "test", "--json",
                "--steps", str(a.steps), "--starts", str(a.starts)]
        if a.positions:
            args.append("--positions")
        if a.goal_prior:
            args.append("--goal-prior")
        with contextlib.redirect_stdout(buf):
            madg(args)
        print(json.dumps(json.loads(buf.getvalue().strip().splitlines()[-1])), flush=True)


if __name__ == "__main__":
    main()
