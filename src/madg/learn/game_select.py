"""Training a learned game end to end, with the latent controls' gauge chosen on the
validation split (issue 12, state-only data).

Latent controls (no recorded controls, unknown dynamics) have a gauge: which part of
the observed motion is the dynamics' drift and which the agents' controls.

* "physics": the drift acts off the control directions, every motion along them is
  control.
* "innovation": the drift is the mean motion at the state and the controls are what
  departs from it.

Neither is right for all data (measured, test ADE, k = 10, docs/game_cost.md):

| data | physics | innovation |
|---|---|---|
| noise-driven unicycles | 0.775 | 0.956 |
| goal-seeking circle, positions only | 0.699 | 0.166 |

So with ``latent_gauge="auto"`` (the default) :func:`train_game_model` trains both,
scores each by the evaluation protocol on the val split (the learned game's ADE after
k observed steps) and keeps the better. Data with controls, or with known dynamics,
train once. Data without val episodes keep "physics", and say so.

With ``anchored="auto"`` (the default) and latent controls, the physics gauge's
candidates are the anchored cost (each agent's state relative to its first one as an
input) and the plain one: on outside data anchoring helped on four sets and hurt on a
held-out fifth, and the lower val ADE picked the variant better on test on all eight
sets measured (docs/game_cost.md). The innovation gauge stays plain (anchoring moved
its val ADE by 0.002 or less on five sets and worsened it on a sixth).

Candidates are scored with their regression encoders, and only the kept one's encoder
is then fine-tuned by the likelihood (``finetune="chosen"``; the kept encoder is the
one ``"all"`` gives it, bit for bit). The fine-tuning is about half of a candidate's
encoder time (44 s of 91 s on the crossing). On three sets the choice was the one of
``"all"`` (docs/game_cost.md).

``restarts`` R > 1 trains R initialisations of each candidate (one training run in five
of the crossing ended in a worse optimum, test ADE 0.45 against 0.31-0.36: BENCHMARKS.md)
and keeps one. ``restart_choice="nll"`` (the default) keeps the restart of lowest final
training NLL (:func:`final_nll`), the objective the trainings minimise, so only the kept
restart's encoder is trained: the worse optima end at a higher NLL (0.71-0.73 against
0.59-0.63), and on the five pairs of seeds measured the NLL picked the run that val ADE
picks, or one within 0.03 m of test ADE of it. ``"val_ade"`` trains each restart's
encoder and keeps the lowest val ADE (twice the encoder time).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Literal

import torch

from madg.data.dataset import Dataset
from madg.learn.game_encoder import (
    EncoderResult,
    EncoderSettings,
    finish_embedding_encoder,
    train_embedding_encoder,
)
from madg.learn.game_train import (
    EpochMetrics,
    GameModel,
    GameTrainSettings,
    game_training,
    train_game_cost,
)

Gauge = Literal["physics", "innovation"]
GAUGES: tuple[Gauge, Gauge] = ("physics", "innovation")


@dataclass(frozen=True)
class CandidateSelection:
    """The candidate kept and each candidate's val ADE (None: not scored). Candidates
    are the latent gauges (latent controls, ``latent_gauge="auto"``) times the cost's
    anchoring (latent controls, ``anchored="auto"``) times the ``restarts``
    initialisations, labelled "physics", "innovation", "restart 1", or "innovation,
    anchored, restart 1"."""

    chosen: str
    val_ade: dict[str, float | None]
    observed: int
    reason: str
    latent_gauge: str = "physics"
    restart: int = 0
    anchored: bool = False


def restart_seed(seed: int, restart: int) -> int:
    """The seed of restart r of a training seeded ``seed`` (restart 0: ``seed``)."""
    return seed + 100_003 * restart


def needs_gauge(data: Dataset, settings: GameTrainSettings) -> bool:
    """Whether training has latent controls (so a gauge to choose)."""
    from madg.learn.game_train import resolve_dynamics

    return data.controls is None and resolve_dynamics(data, settings) == "learned"


def candidates(data: Dataset, settings: GameTrainSettings
               ) -> list[tuple[str, str, bool, int]]:
    """(label, latent gauge, anchored, restart) of every training :func:`train_game_model`
    runs: the gauges where latent controls and ``latent_gauge="auto"``, for the physics
    gauge the plain and the anchored cost where ``anchored="auto"``, times the
    restarts."""
    latent = needs_gauge(data, settings)
    gauges: tuple[str, ...] = ((settings.latent_gauge,) if settings.latent_gauge != "auto"
                               or not latent else GAUGES)
    restarts = max(1, settings.restarts)

    def anchorings(gauge: str) -> tuple[bool, ...]:
        # "auto": the anchored cost beside the plain one in the physics gauge only. In the
        # innovation gauge the drift carries the motion: anchoring moved val ADE by at
        # most 0.002 on five outside sets and worsened it by 0.014 on a sixth, and never
        # gave the best candidate (docs/game_cost.md).
        if settings.anchored != "auto":
            return (settings.anchored is True,)
        return (False, True) if latent and gauge == "physics" else (False,)

    choose_anchoring = any(len(anchorings(g)) > 1 for g in gauges)
    return [(", ".join(p for p in (g if len(gauges) > 1 else "",
                                   "anchored" if a and choose_anchoring else "",
                                   f"restart {r}" if restarts > 1 else "") if p) or "plain",
             g, a, r)
            for g in gauges for a in anchorings(g) for r in range(restarts)]


def _val_ade(model: GameModel, data: Dataset, k: int) -> float:
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
    from madg.learn.game_predictor import GamePredictor

    ev = evaluate_predictor(GamePredictor(model, data=data), data,
                            EvaluationSettings(observed=k, split="val"), "learned game")
    return float(ev.metrics()["ade"])


def train_game_model(
    data: Dataset,
    settings: GameTrainSettings,
    encoder: EncoderSettings | None = None,
    observed: int = 10,
    log: Callable[[str], None] | None = None,
    on_epoch: Callable[[EpochMetrics], None] | None = None,
    device: str | torch.device = "cpu",
    finetune: Literal["chosen", "all"] = "chosen",
) -> tuple[GameModel, EncoderResult | None, CandidateSelection | None]:
    """Train the learned game on ``data``'s train split and (``encoder`` not None) its
    embedding encoder; once per candidate (the latent gauges where latent controls and
    ``latent_gauge="auto"``, times ``settings.restarts`` initialisations, the restarts
    first reduced to one by their training NLL where ``restart_choice="nll"``), keeping
    the lowest val ADE after ``observed`` steps. ``finetune="chosen"`` (the default) scores
    the candidates with their regression encoders and fine-tunes only the kept one's by
    the likelihood (its encoder is then the one ``"all"`` gives it, bit for bit);
    ``"all"`` fine-tunes every candidate's before scoring it. Returns the model, the
    encoder's result and the selection (None where there was nothing to choose)."""

    def train(s: GameTrainSettings) -> GameModel:
        return train_game_cost(data, s, log=log, on_epoch=on_epoch, device=device)

    def start(s: GameTrainSettings) -> Iterator[GameModel]:
        return game_training(data, s, log=log, on_epoch=on_epoch, device=device)

    todo = candidates(data, settings)
    trained: dict[str, GameModel] = {}  # the restarts kept by their training NLL
    dropped: dict[str, float] = {}
    if settings.restart_choice == "nll" and settings.restarts > 1:
        todo, trained, dropped = _restarts_by_nll(todo, settings, start, log)

    def one(s: GameTrainSettings, tune: bool = True,
            label: str | None = None) -> tuple[GameModel, EncoderResult | None]:
        model = trained[label] if label in trained else train(s)
        enc = None
        if encoder is not None:
            enc = train_embedding_encoder(model, data, encoder, log=log, device=device,
                                          finetune=tune)
            model.encoder = enc.encoder
        return model, enc

    if len(todo) == 1:  # nothing (more) to choose ("auto" means nothing here)
        label, gauge, anchored, r = todo[0]
        model, enc = one(replace(settings, latent_gauge=gauge,  # type: ignore[arg-type]
                                 anchored=anchored, seed=restart_seed(settings.seed, r)),
                         label=label)
        if not dropped:
            return model, enc, None
        return model, enc, CandidateSelection(
            label, {label: None, **{c: None for c in dropped}}, min(observed, data.horizon - 1),
            _nll_reason(label, trained, dropped, settings), gauge, r, anchored)
    k = min(observed, data.horizon - 1)
    if data.split_subset("val").num_episodes == 0 or data.horizon < 3:
        gauge = "physics" if any(g == "physics" for _, g, _, _ in todo) else todo[0][1]
        plain = next((c for c, g, a, _ in todo if g == gauge and not a), None)
        r = next((q for c, g, a, q in todo if c == plain), 0)
        model, enc = one(replace(settings, latent_gauge=gauge,  # type: ignore[arg-type]
                                 anchored=False, seed=restart_seed(settings.seed, r)),
                         label=plain)
        return model, enc, CandidateSelection(gauge, {}, k, f"no val episodes to choose on: "
                                              f"{gauge}, plain, restart {r}", gauge, r, False)
    results = {}
    for label, gauge, anchored, r in todo:
        if log:
            log(f"candidate {label}: {'scoring' if label in trained else 'training'} (the "
                f"lowest val ADE of {len(todo)} is kept)")
        cand = replace(settings, latent_gauge=gauge,  # type: ignore[arg-type]
                       anchored=anchored, seed=restart_seed(settings.seed, r))
        model, enc = one(cand, tune=finetune == "all", label=label)
        ade = _val_ade(model, data, k)
        results[label] = (model, enc, ade, gauge, anchored, r)
        if log:
            log(f"candidate {label}: val ADE {ade:.4f} (k = {k})")
    chosen = min(results, key=lambda c: results[c][2])
    model, enc, _, gauge, anchored, r = results[chosen]
    if enc is not None and enc.pending is not None:
        if log:
            log(f"candidate {chosen} kept: the encoder's likelihood fine-tuning")
        enc = finish_embedding_encoder(enc, model, log=log)
        model.encoder = enc.encoder
    reason = "lower val ADE" + (f"; {_nll_reason(chosen, trained, dropped, settings)}"
                                if dropped else "")
    return model, enc, CandidateSelection(
        chosen, {**{c: v[2] for c, v in results.items()}, **{c: None for c in dropped}}, k,
        reason, gauge, r, anchored)


def final_nll(model: GameModel, epochs: int | None = None) -> float:
    """A training's final NLL (at ``epochs``, None: the last): the median of its last
    three epochs' mean NLLs (one epoch's spike does not decide)."""
    tail = [m.nll for m in model.history[:epochs][-3:]]
    return float(statistics.median(tail)) if tail else math.inf


def _restarts_by_nll(
    todo: list[tuple[str, str, bool, int]], settings: GameTrainSettings,
    start: Callable[[GameTrainSettings], Iterator[GameModel]],
    log: Callable[[str], None] | None,
) -> tuple[list[tuple[str, str, bool, int]], dict[str, GameModel], dict[str, float]]:
    """The restarts of each (gauge, anchoring) trained for ``settings.restart_epochs``
    epochs (None: all of them), the one of lowest :func:`final_nll` then kept and
    trained to the end: (the candidates left, one per (gauge, anchoring), their trained
    models by label, the dropped restarts' NLLs by label)."""
    trial = trial_epochs(settings)
    groups: dict[tuple[str, bool], list[tuple[str, str, bool, int]]] = {}
    for c in todo:
        groups.setdefault((c[1], c[2]), []).append(c)
    left, kept, dropped = [], {}, {}
    for (gauge, anchored), group in groups.items():
        runs = []
        for label, _, _, r in group:
            if log:
                log(f"candidate {label}: training for {trial} of {settings.epochs} epochs "
                    f"(the lowest training NLL of {len(group)} restarts is kept)")
            it = start(replace(settings, latent_gauge=gauge,  # type: ignore[arg-type]
                               anchored=anchored, seed=restart_seed(settings.seed, r)))
            m = next(it)
            for _ in range(trial - 1):
                m = next(it)
            runs.append((final_nll(m), label, m, it))
            if log:
                log(f"candidate {label}: training NLL {runs[-1][0]:.4f} at epoch {trial}")
        best = min(range(len(runs)), key=lambda j: runs[j][0])
        model = runs[best][2]
        if trial < settings.epochs:
            *_, model = runs[best][3]  # the kept restart trains on to the end
        left.append(group[best])
        kept[runs[best][1]] = model
        here = {lab: v for j, (v, lab, _, _) in enumerate(runs) if j != best}
        dropped.update(here)
        if log:
            log(f"candidate {runs[best][1]} kept: training NLL {runs[best][0]:.4f} at epoch "
                f"{trial}, {final_nll(kept[runs[best][1]]):.4f} at the end (dropped: "
                f"{', '.join(f'{c} {v:.4f}' for c, v in here.items())})")
    return left, kept, dropped


def training_epochs(data: Dataset, settings: GameTrainSettings) -> int:
    """The epochs :func:`train_game_model` trains in all (a progress bar's total): each
    candidate's ``epochs``, less those the restarts dropped by NLL do not run."""
    todo = candidates(data, settings)
    if settings.restart_choice != "nll" or settings.restarts <= 1:
        return len(todo) * settings.epochs
    groups = len({(g, a) for _, g, a, _ in todo})
    return len(todo) * trial_epochs(settings) + groups * (settings.epochs
                                                          - trial_epochs(settings))


def trial_epochs(settings: GameTrainSettings) -> int:
    """The epochs every restart trains before the choice by NLL."""
    if settings.restart_epochs is None:
        return settings.epochs
    return min(settings.restart_epochs, settings.epochs)


def _nll_reason(label: str, kept: dict[str, GameModel], dropped: dict[str, float],
                settings: GameTrainSettings) -> str:
    trial = trial_epochs(settings)
    nlls = ", ".join(f"{c} {v:.4f}" for c, v in dropped.items())
    return (f"restarts by lower training NLL at epoch {trial} ({label} "
            f"{final_nll(kept[label], trial):.4f}; dropped {nlls})")
