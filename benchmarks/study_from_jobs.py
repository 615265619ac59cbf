"""The targets table of the finished jobs of an interrupted ``madg run`` (its
``OUT/jobs/*.pkl``), for one data set and the main k: the study's own pooling, intervals
and verdicts (:func:`madg.evaluate.study.targets.targets`) on what has finished, with the
seeds each method has. Usage: python benchmarks/study_from_jobs.py OUT [--data 0]

The job files are the study's own output (written by ``madg.evaluate.study.cache``), so
they are unpickled; only pass a directory a madg run wrote."""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

from madg.evaluate import statistics as S
from madg.evaluate.study.intervals import episode_values, ratio_interval
from madg.evaluate.study.results import Results
from madg.evaluate.study.targets import targets


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--data", type=int, default=0, help="the data set (generator seed index)")
    a = ap.parse_args()
    res = Results()
    seeds: dict[str, int] = {}
    for path in sorted((a.out / "jobs").glob("*.pkl")):
        rec = pickle.loads(path.read_bytes())  # noqa: S301 (the study's own files)
        key = rec["key"]
        if (key.data or 0) != a.data or key.observed is not None or key.variant:
            continue
        res.merge(rec["results"])
        seeds[key.method] = seeds.get(key.method, 0) + 1
    print("jobs per method:", ", ".join(f"{m} {n}" for m, n in sorted(seeds.items())))
    print("\n| method | seeds | ADE [95 %] |\n|---|---|---|")
    for m in sorted(res.episodes):
        x = episode_values(res, m, "ade")
        if x is not None:
            n = len(res.episodes[m]["ade"])
            print(f"| {m} | {n} | {S.format_interval(S.percentile_interval(x))} |")
    print("\n| ratio of ADE (learned game / b) | [95 %] |\n|---|---|")
    lg = episode_values(res, "learned_game", "ade")
    for b in ("inverse_game", "recurrent_bc", "recurrent_bc_tf", "forecaster",
              "forecaster_k5", "behaviour_cloning", "madg", "oracle"):
        xb = episode_values(res, b, "ade")
        if lg is not None and xb is not None and xb.shape == lg.shape:
            print(f"| {b} | {S.format_interval(ratio_interval(lg, xb))} |")
    print("\n| target | reference | measured [95 %] | verdict |\n|---|---|---|---|")
    for t in targets(res):
        r = t.row()
        print("| " + " | ".join(r.values()) + " |")


if __name__ == "__main__":
    main()
