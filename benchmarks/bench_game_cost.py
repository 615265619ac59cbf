"""Benchmark of the learned game cost (issue 12): training epoch time, prediction time
and ADE/FDE at k = 10 on the test split against constant velocity and behaviour
cloning, and transfer of the 2-agent model to N-agent data.

    madg generate --scenario crossing --episodes 500 --seed 0 --out /tmp/gc/crossing.h5
    madg generate --scenario crossing --agents 3 --episodes 300 --seed 1 --out /tmp/gc/crossing3.h5
    python benchmarks/bench_game_cost.py /tmp/gc/crossing.h5 --transfer /tmp/gc/crossing3.h5

After the cost, the amortised embedding encoder is trained (``madg.learn.game_encoder``;
``--no-encoder`` skips it, and a loaded model that has one keeps it). The learned game is
scored with the encoder's embeddings (the default) and with the candidate starts and
the likelihood fit (the path without an encoder); ``--val`` also scores the predictor
variants on the val split (encoder alone, encoder + fit under its prior, candidates +
fit) to choose the defaults.

Prints one line per measurement and writes them as JSON (``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from madg.data.dataset import Dataset
from madg.data.io import load
from madg.errors import DataError
from madg.evaluate.baselines import BCSettings, ConstantVelocity, train_behaviour_cloning
from madg.evaluate.protocol import (
    EvaluationSettings,
    PredictionInfo,
    Predictor,
    evaluate_predictor,
)
from madg.learn.game_checkpoint import load_game_model, save_game_model
from madg.learn.game_encoder import EncoderSettings, train_embedding_encoder
from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
from madg.learn.game_train import GameModel, GameTrainSettings, train_game_cost


def _score(name: str, predictor: Predictor, data: Dataset, k: int,
           out: dict[str, Any], split: str = "test") -> None:
    ev = evaluate_predictor(predictor, data, EvaluationSettings(observed=k, split=split),
                            method=name)
    out[name] = {"ade": ev.ade, "fde": ev.fde, "seconds": ev.runtime_s,
                 "goal_reach": ev.goal_reach_rate, "collision": ev.collision_rate,
                 "episodes": ev.num_episodes}
    extra = ""
    report = getattr(predictor, "report", None)
    if report is not None:
        out[name]["not_converged"] = report.not_converged
        extra = f"  solves not converged {report.not_converged}"
    print(f"{name:>28}: ADE {ev.ade:.3f}  FDE {ev.fde:.3f}  goal reach "
          f"{ev.goal_reach_rate}  {ev.runtime_s:.1f} s ({ev.num_episodes} episodes){extra}",
          flush=True)


def _interaction(model: GameModel, data: Dataset, k: int, out: dict[str, Any]) -> None:
    """How much the other agents move the learned game's predictions: the joint solve
    against each agent's game solved alone with the same embeddings (test split)."""
    te = torch.nonzero(data.split == 2).flatten()
    obs = data.states[te, : k + 1]
    E, _, N, n = obs.shape
    info = PredictionInfo(observed=k, steps=data.horizon - k, dt=data.dt,
                          dynamics=data.dynamics, scenario=data.scenario, episodes=te,
                          controls=None if data.controls is None else data.controls[te, :k])
    p = GamePredictor(model, GamePredictorSettings(), data=data)
    goals = p._goals(info)
    e = p.fit_embeddings(obs, info, goals)
    joint = p.predict_from(obs, e, info.steps, goals)
    alone = p.predict_from(obs.transpose(1, 2).reshape(E * N, k + 1, 1, n),
                           e.reshape(E * N, 1, -1), info.steps,
                           None if goals is None else goals.reshape(E * N, 1, -1))
    alone = alone.reshape(E, N, -1, n).transpose(1, 2)
    shift = float((joint[..., :2] - alone[..., :2]).norm(dim=-1).mean())
    out["interaction_shift_m"] = shift
    print(f"{'interaction':>28}: the others move the predicted paths by {shift:.3f} m on "
          f"average (joint solve against each agent alone)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("data", type=Path)
    ap.add_argument("--transfer", type=Path, nargs="*", default=[],
                    help="data sets with other agent counts to score the model on")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=20)
    ap.add_argument("--goal-conditioned", action="store_true")
    ap.add_argument("--fit-steps", type=int, default=None,
                    help="likelihood-fit steps (default: the predictor's, 0 from the encoder, "
                         "30 from the candidates)")
    ap.add_argument("--fit-lr", type=float, default=0.1)
    ap.add_argument("--encoder-prior", type=float, default=1.0)
    ap.add_argument("--no-encoder", action="store_true")
    ap.add_argument("--val", action="store_true", help="score predictor variants on val")
    ap.add_argument("--pad", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--prior-weight", type=float, default=3.0)
    ap.add_argument("--no-terminal", action="store_true")
    ap.add_argument("--observed", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", type=Path, help="load a trained GameModel instead (a "
                    "game_model.pt checkpoint, or a pickle {'m': model} of an older run)")
    ap.add_argument("--save", type=Path, help="save the model here (game-model checkpoint)")
    ap.add_argument("--no-bc", action="store_true")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    data = load(a.data)
    res: dict[str, Any] = {"data": str(a.data), "args": {k: str(v) for k, v in vars(a).items()}}
    if a.model is not None:
        try:
            model: GameModel = load_game_model(a.model)
        except DataError:  # a pickle of an older run, written by this script
            model = torch.load(a.model, weights_only=False)["m"]
            model.encoder = getattr(model, "encoder", None)
    else:
        s = GameTrainSettings(epochs=a.epochs, batch_size=a.batch_size, seed=a.seed,
                              goal_conditioned=a.goal_conditioned, terminal=not a.no_terminal)
        start = time.perf_counter()
        model = train_game_cost(data, s, log=lambda line: print(line, flush=True))
        total = time.perf_counter() - start
        secs = [h.seconds for h in model.history]
        res["train"] = {"episodes": int((data.split == 0).sum()), "epochs": len(secs),
                        "epoch_median_s": statistics.median(secs), "total_s": total,
                        "final_nll": model.history[-1].nll}
        print(f"training: {len(secs)} epochs over {res['train']['episodes']} episodes, "
              f"median epoch {statistics.median(secs):.2f} s, total {total:.0f} s", flush=True)
    if model.encoder is None and not a.no_encoder:
        enc = train_embedding_encoder(model, data, EncoderSettings(seed=a.seed))
        model.encoder = enc.encoder
        m = enc.metrics
        res["encoder"] = {"holdout_mse": m.holdout_mse, "mean_embedding_mse":
                          m.mean_embedding_mse, "mse_by_k": m.mse_by_k, "seconds": m.seconds,
                          "epochs": m.epochs}
        print(f"encoder: held-out embedding mse {m.holdout_mse:.4f} (mean embedding "
              f"{m.mean_embedding_mse:.4f}; by k {m.mse_by_k}), {m.epochs} epochs, "
              f"{m.seconds:.0f} s", flush=True)
    if a.save is not None:
        save_game_model(model, a.save)
    ps = GamePredictorSettings(fit_steps=a.fit_steps, fit_lr=a.fit_lr, pad=a.pad,
                               candidates=a.candidates, prior_weight=a.prior_weight,
                               encoder_prior=a.encoder_prior)
    cand = dataclasses.replace(ps, start="candidates")
    k = a.observed
    if a.val and model.encoder is not None:
        res["val"] = {}
        variants = {"encoder alone": dataclasses.replace(ps, fit_steps=0),
                    "encoder + 10 fit steps (prior 1)": dataclasses.replace(
                        ps, fit_steps=10, encoder_prior=1.0),
                    "encoder + 10 fit steps (prior 10)": dataclasses.replace(
                        ps, fit_steps=10, encoder_prior=10.0),
                    "candidates + 30 fit steps": dataclasses.replace(cand, fit_steps=30)}
        print("-- val split", flush=True)
        for name, v in variants.items():
            _score(name, GamePredictor(model, v, data=data), data, k, res["val"], "val")
        print("-- test split", flush=True)
    res["scores"] = {}
    _score("learned game", GamePredictor(model, ps, data=data), data, k, res["scores"])
    if data.num_agents > 1:
        _interaction(model, data, k, res["scores"]["learned game"])
    if model.encoder is not None:
        _score("learned game (candidates + fit)", GamePredictor(model, cand, data=data), data,
               k, res["scores"])
    _score("constant velocity", ConstantVelocity(), data, k, res["scores"])
    if not a.no_bc:
        bc = train_behaviour_cloning(data, BCSettings(seed=a.seed))
        _score("behaviour cloning", bc, data, k, res["scores"])
    for path in a.transfer:
        other = load(path)
        key = f"transfer {other.num_agents} agents"
        res[key] = {}
        print(f"-- {path}: {other.num_agents} agents", flush=True)
        _score(f"learned game ({data.num_agents}-agent model)",
               GamePredictor(model, ps, data=other), other, k, res[key])
        _score("constant velocity", ConstantVelocity(), other, k, res[key])
        if not a.no_bc:
            bc3 = train_behaviour_cloning(other, BCSettings(seed=a.seed))
            _score(f"behaviour cloning ({other.num_agents}-agent)", bc3, other, k, res[key])
    if a.out is not None:
        a.out.write_text(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
