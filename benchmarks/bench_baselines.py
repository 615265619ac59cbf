"""Fit and evaluate the prediction baselines on one data set: training time on one core,
ADE/FDE at k with 95 % paired-bootstrap intervals over test episodes, verdicts.

Methods: today's constant velocity (one-step) and MLP behaviour cloning; least-squares
constant velocity / acceleration (window chosen on the validation split); recurrent
behaviour cloning (teacher forcing only, and with the closed-loop rollout loss); the
social forecaster (deterministic) and its K-mode variant (min-ADE_K / min-FDE_K).
Training uses the train split, every choice the validation split; the test split is
scored once per method. Tune on a data set of another generator seed than the study's
(the study uses seed 0; the figures in BENCHMARKS.md come from seed 7):

    .venv/bin/madg generate --scenario crossing --episodes 500 --seed 7 \
        --out /tmp/bl/crossing_s7.h5
    .venv/bin/python benchmarks/bench_baselines.py --data /tmp/bl/crossing_s7.h5
        [--observed 10] [--methods ...] [--seeds 1] [--threads 1] [--out result.json]

Timings: wall-clock and this process's CPU seconds (the honest one-core figure on a
shared machine, where wall-clock time also counts other processes' turns).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import Dataset
from madg.data.io import load_dataset
from madg.evaluate import sampling
from madg.evaluate import statistics as S
from madg.evaluate.baselines import BCSettings, ConstantVelocity, train_behaviour_cloning
from madg.evaluate.baselines.fitting import PREDICTION_BASELINES, fit_baseline
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

METHODS = ("constant_velocity", "behaviour_cloning", *PREDICTION_BASELINES)


def fit(name: str, data: Dataset, k: int, seed: int, progress: bool) -> tuple[Any, dict]:
    """The fitted predictor and what the fit reports."""
    if name == "constant_velocity":
        return ConstantVelocity(), {}
    if name == "behaviour_cloning":
        return train_behaviour_cloning(data, BCSettings(seed=seed)), {}
    fitted = fit_baseline(name, data, k, seed, progress=progress)
    keep = ("best_epoch", "best_val_ade", "epochs_run", "window", "anchored", "val_ade")
    return fitted.predictor, {key: v for key, v in fitted.settings.items() if key in keep}


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--merge", type=Path, nargs="+", default=[],
                    help="earlier --out files whose methods join the table")
    ap.add_argument("--observed", type=int, default=10)
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reference", default="forecaster",
                    help="method the others are compared with (paired difference)")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = load_dataset(args.data)
    k = args.observed
    ev = EvaluationSettings(observed=k)
    rows: dict[str, dict[str, Any]] = {}
    episode_ade: dict[str, torch.Tensor] = {}
    for name in args.methods:
        learned = name not in ("constant_velocity", "cv_least_squares", "ca_least_squares")
        seeds = range(args.seeds if learned else 1)
        per_seed, info = [], []
        for seed in seeds:
            (pred, extra), wall, cpu = timed(lambda s=seed, m=name: fit(m, data, k, s,
                                                                args.progress))
            e = evaluate_predictor(pred, data, ev, name)
            row = {"seed": seed, "fit_wall_s": wall, "fit_cpu_s": cpu, "ade": e.ade,
                   "fde": e.fde, **extra}
            if name == "forecaster_k5":
                se = sampling.evaluate_samples(pred, data, 5, ev, name)
                row |= {"min_ade_5": se.min_ade, "min_fde_5": se.min_fde}
            per_seed.append(S.episode_ade(e.predicted, e.target))
            info.append(row)
            print(json.dumps({"method": name, **row}), flush=True)
        stack = torch.stack(per_seed)  # (seeds, E)
        episode_ade[name] = stack.mean(0)
        ci = S.percentile_interval(episode_ade[name])
        rows[name] = {"ade": S.format_interval(ci), "runs": info,
                      "episode_ade": episode_ade[name].tolist(),
                      "ade_seed_spread": str(S.seed_spread(stack.mean(1)))}
    for path in args.merge:
        for name, r in json.loads(path.read_text())["methods"].items():
            rows.setdefault(name, r)
            episode_ade.setdefault(name, torch.tensor(r["episode_ade"], dtype=torch.float64))
    ref = args.reference if args.reference in episode_ade else None
    print(f"\n{data.scenario}, seed {data.seed}, k={k}, {int((data.split == 2).sum())} test "
          f"episodes, load average {os.getloadavg()[0]:.1f}")
    print(f"{'method':24s} {'ADE [95% CI]':24s} {'FDE':>6s} {'fit cpu s':>9s} "
          f"{'fit wall s':>10s}  vs {ref}")
    for name, r in rows.items():
        run = r["runs"][0]
        verdict = ""
        if ref is not None and name != ref:
            c = S.compare(episode_ade[name], episode_ade[ref])
            verdict = f"{S.format_interval(c.difference)} {c.verdict.value}"
            r["vs_reference"] = verdict
        print(f"{name:24s} {r['ade']:24s} {run['fde']:6.3f} {run['fit_cpu_s']:9.1f} "
              f"{run['fit_wall_s']:10.1f}  {verdict}")
    if args.out:
        args.out.write_text(json.dumps({"data": str(args.data), "observed": k,
                                        "methods": rows}, indent=1))


if __name__ == "__main__":
    main()
