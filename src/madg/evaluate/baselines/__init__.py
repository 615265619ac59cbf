"""Baselines of the evaluation: constant velocity, behaviour cloning, MA-IRL (the prior
work's inverse solution, with a goal-learning extension) and the true-cost oracle.
Each is a predictor of :mod:`madg.evaluate.protocol` and runnable on its own."""

from madg.evaluate.baselines.behaviour_cloning import (
    BCSettings,
    BehaviourCloning,
    inverse_controls,
    train_behaviour_cloning,
)
from madg.evaluate.baselines.constant_velocity import ConstantVelocity, constant_velocity
from madg.evaluate.baselines.mairl import (
    Demonstrations,
    MAIRLResult,
    MAIRLSettings,
    RolloutSettings,
    feature_counts,
    mairl,
)
from madg.evaluate.baselines.mairl_predictor import (
    MAIRLPredictor,
    dataset_demonstrations,
    dataset_game_builder,
    prior_goals,
)
from madg.evaluate.baselines.oracle import Oracle, OracleSettings, continue_game

__all__ = [
    "BCSettings",
    "BehaviourCloning",
    "ConstantVelocity",
    "Demonstrations",
    "MAIRLPredictor",
    "MAIRLResult",
    "MAIRLSettings",
    "Oracle",
    "OracleSettings",
    "RolloutSettings",
    "constant_velocity",
    "continue_game",
    "dataset_demonstrations",
    "dataset_game_builder",
    "feature_counts",
    "inverse_controls",
    "mairl",
    "prior_goals",
    "train_behaviour_cloning",
]
