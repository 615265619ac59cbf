"""When can the learned game's restarts be chosen? Each model seed's two restarts
(seeds s and s + 100003) are trained for the full epochs on the study's data set, their
per-epoch training NLLs kept; then, for each epoch e, whether the choice by NLL at e
(the median of epochs e-2..e, ``final_nll(model, e)``) is the choice at the end, and
the final NLL the choice at e keeps against the better one.

    .venv/bin/python benchmarks/restart_choice.py OUT.json [SEED ...]
        [--data REPORT/data/crossing.h5 | --data-seed 0 --episodes 500] [--epochs 30]

(GameTrainSettings.restart_epochs, docs/game_cost.md: 6 seeds on the study's data gave
the final choice at epoch 12 in 6 of 6, at epoch 10 in 5 of 6.)
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from madg.data.generate import GenerateSettings, generate
from madg.data.io import write_json
from madg.learn.game_select import restart_seed
from madg.learn.game_train import GameTrainSettings, train_game_cost


def agreement(nlls: dict[str, list[float]], epochs: tuple[int, ...]) -> dict[int, dict]:
    """Per epoch e: the seeds whose choice at e is the final one, and the final NLL each
    choice at e keeps (against the better final NLL)."""
    seeds = sorted({k.rsplit("-", 1)[0] for k in nlls if k.endswith("-1")}, key=int)
    out = {}
    for e in epochs:
        rows = []
        for s in seeds:
            runs = [nlls[f"{s}-{r}"] for r in (0, 1)]
            at_e = [statistics.median(h[:e][-3:]) for h in runs]
            end = [statistics.median(h[-3:]) for h in runs]
            pick, best = int(at_e[1] < at_e[0]), int(end[1] < end[0])
            rows.append({"seed": int(s), "same": pick == best, "kept_final_nll": end[pick],
                         "best_final_nll": end[best]})
        out[e] = {"same": sum(r["same"] for r in rows), "of": len(rows), "seeds": rows}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4, 5])
    p.add_argument("--data", type=Path, help="a data set (e.g. madg run's report/data/"
                   "crossing.h5); else the crossing of --data-seed, --episodes")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--epochs", type=int, default=30)
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.data is not None:
        from madg.data.io import load

        data = load(a.data)
    else:
        data = generate(GenerateSettings(scenario="crossing", episodes=a.episodes,
                                         seed=a.data_seed))
    nlls: dict[str, list[float]] = {}
    for s in a.seeds:
        for r in (0, 1):
            t = time.perf_counter()
            m = train_game_cost(data, GameTrainSettings(epochs=a.epochs,
                                                        seed=restart_seed(s, r)))
            nlls[f"{s}-{r}"] = [h.nll for h in m.history]
            final = statistics.median(nlls[f"{s}-{r}"][-3:])
            print(f"seed {s} restart {r}: final NLL {final:.4f} "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)
    table = agreement(nlls, tuple(e for e in (3, 6, 8, 10, 12, 15, a.epochs) if e <= a.epochs))
    for e, row in table.items():
        print(f"choice at epoch {e}: the final one for {row['same']} of {row['of']} seeds")
    write_json(a.out, {"nll": nlls, "agreement": {str(e): v for e, v in table.items()}})


if __name__ == "__main__":
    main()
