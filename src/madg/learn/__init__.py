"""Guided cost learning in multi-agent dynamic games (the paper's model, Sec. III).

Jointly learned PolicyNet, CostNet, DynamicsNet (or known dynamics) and private agent
embeddings; the paper's losses with working gradients; mini-batch training with
validation on held-out agents, checkpoints, resume and DDP; online embeddings for new
agents; the learned cost and dynamics as madg game components. See docs/model.md.

Entry points: ``from madg.learn.train import train`` and
``from madg.learn.adapt import adapt`` (not re-exported here, so the module names
``madg.learn.train`` / ``madg.learn.adapt`` keep naming the modules).
"""

from madg.learn.adapt import Adaptation, fit_embeddings, predict, prediction_errors
from madg.learn.checkpoint import Run, load_checkpoint, load_run, model_from_checkpoint
from madg.learn.config import TERMS, LossConfig, ModelConfig, TrainConfig, merge
from madg.learn.game_dynamics import LearnedDynamics
from madg.learn.learned_cost import LearnedCost, ModelDynamics, learned_game
from madg.learn.losses import (
    LossOutput,
    acceleration_loss,
    compute_losses,
    dynamics_loss,
    ece_loss,
    embedding_loss,
    entropy_loss,
    log_det,
)
from madg.learn.model import MADGModel, ModelSpec, compute_stats
from madg.learn.networks import CostNet, DynamicsNet, EgoPolicy, JointPolicy
from madg.learn.presets import PRESETS, preset
from madg.learn.train import TrainResult

__all__ = [
    "PRESETS",
    "TERMS",
    "Adaptation",
    "CostNet",
    "DynamicsNet",
    "EgoPolicy",
    "JointPolicy",
    "LearnedCost",
    "LearnedDynamics",
    "ModelDynamics",
    "LossConfig",
    "LossOutput",
    "MADGModel",
    "ModelConfig",
    "ModelSpec",
    "Run",
    "TrainConfig",
    "TrainResult",
    "acceleration_loss",
    "compute_losses",
    "compute_stats",
    "dynamics_loss",
    "ece_loss",
    "embedding_loss",
    "entropy_loss",
    "fit_embeddings",
    "learned_game",
    "load_checkpoint",
    "load_run",
    "log_det",
    "merge",
    "model_from_checkpoint",
    "predict",
    "prediction_errors",
    "preset",
]
