"""The learned game's spread over model seeds on the study's data set, and whether the
validation split sees it: per seed, the val and test ADE (k = 10), the last training
NLL, the encoder's held-out error and the test episodes' ADE quantiles (is a bad seed
bad everywhere or on a few runaway episodes?).

    .venv/bin/python benchmarks/learned_game_seeds.py OUT.json [SEED ...]
        [--data-seed 0] [--episodes 500] [--set FIELD=VALUE ...]

Each seed is ``madg run``'s learned_game job (``fit_method("learned_game", ...)``);
``--set`` changes a GameTrainSettings field of every seed's training (a variant against
the defaults, e.g. ``--set control_noise=0.05``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from madg.data.generate import GenerateSettings, generate
from madg.data.io import write_json
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.evaluate.study.methods import fit_method


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--observed", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.set:
        import madg.learn.game_train as gtm

        base = gtm.GameTrainSettings
        types = {f.name: f.type for f in dataclasses.fields(base)}
        over: dict[str, object] = {}
        for item in a.set:
            key, _, value = item.partition("=")
            if key not in types:
                raise SystemExit(f"--set {item}: no GameTrainSettings field {key!r}")
            kind = type(getattr(base(), key))
            over[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)

        def settings(**kw: object) -> object:  # the study builds its settings by name
            return base(**{**over, **kw})  # type: ignore[arg-type]

        gtm.GameTrainSettings = settings  # type: ignore[assignment,misc]
    data = generate(GenerateSettings(scenario="crossing", episodes=a.episodes,
                                     seed=a.data_seed))
    rows = []
    for seed in a.seeds:
        t0 = time.perf_counter()
        fitted = fit_method("learned_game", data, a.observed, seed)
        model = fitted.predictor.model
        row: dict[str, object] = {"seed": seed, "train_s": time.perf_counter() - t0,
                                  "last_nll": model.history[-1].nll,
                                  "skipped_last_epoch": model.history[-1].skipped_games}
        for split in ("val", "test"):
            ev = evaluate_predictor(fitted.predictor, data,
                                    EvaluationSettings(observed=a.observed, split=split))
            per = (ev.predicted[..., :2] - ev.target[..., :2]).norm(dim=-1).mean((1, 2))
            row[f"{split}_ade"] = float(ev.ade)
            q = torch.quantile(per.double(), torch.tensor([0.5, 0.9, 1.0], dtype=torch.float64))
            row[f"{split}_ade_q50_q90_max"] = [round(float(v), 4) for v in q]
        rows.append(row)
        print(json.dumps(row), flush=True)
        write_json(a.out, {"data_seed": a.data_seed, "episodes": a.episodes, "set": a.set,
                           "rows": rows})


if __name__ == "__main__":
    main()
