"""Named training configurations.

* ``default``: the working model, with defaults chosen by experiment (docs/model.md).
* ``prototype``: the reproduce mode, the configuration of the paper's prototype
  (github.com/VarunVejalla/cost-learning-dynamic, ``new-models/full_training.py``):
  one embedding of size 16 per agent index shared by every episode, the joint PolicyNet
  64-64, CostNet 128-64 and DynamicsNet 256 (one hidden layer, predicting the next
  state itself), all ReLU; the paper's loss weights (dynamics 1, entropy 0.1, ECE 0.1,
  acceleration 0.1, embedding 0.1), the pure Laplace ECE loss (no correction term:
  a ReLU cost is piecewise linear in the control, so exp(-C) is not even normalisable),
  diagonal log-determinant; Adam at 1e-3 with no
  schedule, clipping or weight decay; batches of 60 transitions (one 60-step
  trajectory per step in the prototype); 100 epochs, no early stopping. Meant for the
  ``maxent-madg`` data. The prototype's bugs are *not* reproduced (its detached ECE
  action, its gradient-free acceleration loss on ground-truth states, its 10 of 500
  trajectories): this preset shows what its configuration does once the losses work.
  Its ReLU CostNet has an exactly zero control Hessian, so the entropy term is the
  constant soft floor there, as in the prototype.
* ``quick``: tiny networks and few epochs, for smoke tests and ``--quick`` pipelines.
"""

from __future__ import annotations

from madg.errors import MadgError
from madg.learn.config import LossConfig, ModelConfig, TrainConfig

PROTOTYPE = TrainConfig(
    model=ModelConfig(
        policy="joint", policy_hidden=64, policy_layers=2,
        cost_hidden=128, cost_layers=2, cost_context="joint", cost_form="mlp",
        dynamics="learned", dynamics_hidden=256, dynamics_layers=1, dynamics_residual=False,
        activation="relu", cost_activation="relu", layer_norm=False,
        embedding_dim=16, embedding="index",
    ),
    loss=LossConfig(dynamics=1.0, entropy=0.1, ece=0.1, acceleration=0.1, embedding=0.1,
                    logdet="diagonal", rollout_steps=1, correction=0.0),
    epochs=100, batch_size=60, optimizer="adam", lr=1e-3, weight_decay=0.0,
    schedule="constant", grad_clip=0.0, patience=0, val_adapt_steps=0,
)

QUICK = TrainConfig(
    model=ModelConfig(policy_hidden=32, policy_layers=1, cost_hidden=16, cost_layers=1,
                      dynamics_hidden=32, dynamics_layers=1, embedding_dim=4),
    epochs=3, batch_size=256, patience=0, val_adapt_steps=5, figure_episodes=2,
)

PRESETS: dict[str, TrainConfig] = {
    "default": TrainConfig(),
    "prototype": PROTOTYPE,
    "quick": QUICK,
}


def preset(name: str) -> TrainConfig:
    """The configuration called ``name`` (see :data:`PRESETS`)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise MadgError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}") from None
