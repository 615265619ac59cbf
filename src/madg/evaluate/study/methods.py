"""Every method other than madg's policy model, fitted by name for the study and for
``madg evaluate --methods``: :func:`fit_method` returns the protocol's predictor and its
resolved settings (written beside the results).

Names (:data:`madg.evaluate.study.settings.BASELINES`): the baselines of
:mod:`madg.evaluate.baselines` (constant velocity, behaviour cloning, the oracle,
MA-IRL with goals learned, and the prediction baselines of
:mod:`madg.evaluate.baselines.fitting`), ``inverse_game`` (the known-features inverse
game of :mod:`madg.inverse`, the ceiling) and ``learned_game`` (the learned game cost of
:mod:`madg.learn.game_train`, predicting by solving the learned game). Every fit uses the
train and validation splits only."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from madg.data.dataset import Dataset
from madg.errors import InvalidValueError
from madg.evaluate.study.settings import BASELINES


@dataclass(frozen=True)
class MethodSettings:
    """The budgets of :func:`fit_method` (the study's fields of the same names)."""

    quick: bool = False
    """Tiny budgets for smoke runs."""
    inverse_starts: int = 1
    """Starts per episode of the inverse game's fit."""
    inverse_steps: int = 32
    """BFGS iterations per start of the inverse game's fit."""
    game_epochs: int = 30
    """Training epochs of the learned game cost."""
    game_restarts: int = 2
    """Initialisations of the learned game's training, the lowest val ADE kept."""
    game_restart_epochs: int | None = 12
    """Epochs each restart trains before the choice (GameTrainSettings.restart_epochs)."""


def method_settings(s: Any) -> MethodSettings:
    """The budgets of :func:`fit_method` of a study's settings (a ``StudySettings``)."""
    return MethodSettings(quick=s.quick, inverse_starts=s.inverse_starts,
                          inverse_steps=s.inverse_steps, game_epochs=s.game_epochs,
                          game_restarts=s.game_restarts,
                          game_restart_epochs=s.game_restart_epochs)


@dataclass(frozen=True)
class FittedMethod:
    """A fitted method: its predictor and its resolved settings (JSON-ready)."""

    name: str
    predictor: Any
    settings: dict[str, Any] = field(default_factory=dict)


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x if isinstance(x, int | float | str | bool) or x is None else str(x)


def inverse_settings(data: Dataset, starts: int, steps: int) -> Any:
    """``madg infer``'s settings with ``starts`` x ``steps`` (BFGS iterations): the data's
    temperature and the empirical prior of the training split's parameters (where the
    data hold them; madg.inverse.known.fit_dataset)."""
    from madg.inverse.fit import InverseSettings

    spec = data.generation
    tau = spec.temperature if spec is not None and spec.temperature is not None else 0.2
    return InverseSettings(starts=starts, steps=steps, noise=0.05, temperature=float(tau))


def fit_method(name: str, data: Dataset, observed: int, seed: int = 0,
               settings: MethodSettings | None = None) -> FittedMethod:
    """Fit the method ``name`` on ``data`` for predictions after k = ``observed`` steps
    (seed ``seed`` where it trains). InvalidValueError listing the valid names."""
    from madg.evaluate.baselines import (
        BCSettings,
        ConstantVelocity,
        MAIRLPredictor,
        MAIRLSettings,
        Oracle,
        RolloutSettings,
        train_behaviour_cloning,
    )
    from madg.evaluate.baselines.fitting import PREDICTION_BASELINES, fit_baseline

    ms = settings or MethodSettings()
    if name not in BASELINES or name == "prototype":
        valid = [b for b in BASELINES if b != "prototype"]
        raise InvalidValueError(f"unknown method {name!r}; choose from {', '.join(valid)}")
    if name == "constant_velocity":
        return FittedMethod(name, ConstantVelocity(), {"history": 1})
    if name == "behaviour_cloning":
        bc = BCSettings(seed=seed, steps=200 if ms.quick else 1500)
        return FittedMethod(name, train_behaviour_cloning(data, bc), _jsonable(bc))
    if name == "oracle":
        return FittedMethod(name, Oracle(data), {})
    if name == "mairl_goal":
        mset = MAIRLSettings(iterations=3 if ms.quick else 12, schedule="simultaneous",
                             rollout=RolloutSettings(mode="closed_loop", rollouts=10,
                                                     control_noise=None))
        return FittedMethod(name, MAIRLPredictor(data, settings=mset), _jsonable(mset))
    if name in PREDICTION_BASELINES:
        fb = fit_baseline(name, data, observed, seed=seed, quick=ms.quick)
        return FittedMethod(name, fb.predictor, _jsonable(fb.settings))
    if name == "inverse_game":
        from madg.inverse.predictor import InversePredictor

        inv = inverse_settings(data, ms.inverse_starts, ms.inverse_steps)
        return FittedMethod(name, InversePredictor(data, inv), _jsonable(inv))
    # learned_game, learned_game_goals
    from madg.learn.game_encoder import EncoderSettings
    from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
    from madg.learn.game_select import train_game_model
    from madg.learn.game_train import GameTrainSettings

    goals = name == "learned_game_goals"
    gt = GameTrainSettings(epochs=ms.game_epochs, seed=seed, goal_conditioned=goals,
                           restarts=ms.game_restarts, restart_epochs=ms.game_restart_epochs)
    # The embeddings from the amortised encoder alone (docs/game_cost.md, chosen on val).
    gp = GamePredictorSettings()
    es = EncoderSettings(seed=seed, epochs=20 if ms.quick else 400)
    model, _, _ = train_game_model(data, gt, es, observed=observed)
    return FittedMethod(name, GamePredictor(model, gp, data=data),
                        {"train": _jsonable(gt), "predictor": _jsonable(gp),
                         "encoder": _jsonable(es)})
