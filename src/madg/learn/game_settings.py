"""The settings of the learned game's training (:func:`madg.learn.game_train.
train_game_cost`), of its candidates and restarts (:func:`madg.learn.game_select.
train_game_model`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from madg.errors import InvalidValueError
from madg.learn.config import check_types


@dataclass(frozen=True)
class GameTrainSettings:
    """Settings of :func:`train_game_cost`."""

    epochs: int = 30
    """Passes over the training windows."""
    batch_size: int = 20
    """Windows per Adam step."""
    lr: float = 3e-3
    """Adam learning rate of the networks (cosine-decayed to 10 %)."""
    embedding_lr: float = 3e-2
    """Adam learning rate of the embeddings (each row only sees its own windows)."""
    embedding_dim: int = 8
    """d: size of each agent's private embedding."""
    hidden: int = 32
    """Hidden width of the cost networks."""
    layers: int = 2
    """Hidden layers of the cost networks."""
    activation: str = "silu"
    """Smooth activation of the cost networks."""
    temperature: float = 1.0
    """ECE temperature tau of the likelihood (fixes the cost's scale: the gauge)."""
    embedding_weight: float = 0.1
    """Weight of the paper's embedding loss."""
    goal_conditioned: bool = False
    """Give the data's goals to the cost as an input (needs ``params["goal"]``)."""
    anchored: bool | Literal["auto"] = "auto"
    """Give each agent's state relative to its first state in the episode to the cost
    as an input (:attr:`madg.learn.game_cost.GameCostSpec.anchored`). "auto": where the
    controls are latent, both variants of the physics gauge are candidates of
    :func:`madg.learn.game_select.train_game_model` and the lower val ADE is kept (on
    outside data val ADE picked the variant better on test on all eight sets measured:
    docs/game_cost.md); with recorded controls, in the innovation gauge, or in one call
    of :func:`train_game_cost`, off."""
    terminal: bool = True
    """Learn a terminal cost as well (crossing, k = 10: test ADE 0.59 with it, 0.84
    without, same 30-epoch schedule)."""
    window: int | None = None
    """Steps per training window; None: whole episodes."""
    dynamics: str = "auto"
    """"auto" (the data's built-in model if it names one, else learned), "known" or
    "learned"."""
    control_dim: int | None = None
    """Latent control size for learned dynamics without recorded controls (None: the
    recorded size, else 2, a planar acceleration or velocity)."""
    dynamics_weight: float = 1.0
    """Weight of the one-step dynamics loss (learned dynamics)."""
    dynamics_hidden: int = 64
    """Hidden width of the learned dynamics network (two layers)."""
    dynamics_affine: bool = True
    """Learned dynamics with latent controls: x' = x + sigma_dx (f(x) + G(x) u) with
    orthonormal columns of G and the drift f off their span
    (:class:`madg.learn.networks.DynamicsNet`'s ``control_affine``), so a unit latent
    control moves the state by one step-std whatever the weights, and the latent control
    of each observed step is the closed-form u = G' ((x' - x) / sigma_dx - f)
    (:meth:`LearnedDynamics.latent_controls`). False: the unconstrained network, whose
    latent controls are found by Gauss-Newton (slower; its control response shrank to
    singular values ~0.01 in the earlier design)."""
    latent_gauge: Literal["auto", "physics", "innovation"] = "auto"
    """Latent controls' gauge: "physics" (the motion along the control directions is the
    control's, the drift acts off them), "innovation" (the drift is the mean motion, the
    latent controls penalised in the dynamics loss: their innovations) or "auto" (both
    trained, the better on val kept: :func:`madg.learn.game_select.train_game_model`;
    one call of :func:`train_game_cost` takes it as "physics")."""
    restarts: int = 2
    """Initialisations (seeds seed + 100003 r) trained by :func:`madg.learn.game_select.
    train_game_model`, one kept by ``restart_choice``. 2: crossing test ADE 0.331 +- 0.026
    over 5 seeds against 0.352 +- 0.057 with 1 (BENCHMARKS.md). The study sets its own."""
    restart_choice: Literal["nll", "val_ade"] = "nll"
    """"nll": the restart of lowest training NLL (median of its last 3 epochs' means; no
    encoder per restart); "val_ade": each restart's encoder trained, lowest val ADE."""
    restart_epochs: int | None = None
    """"nll": the epochs every restart trains before the choice; the kept one then
    trains on to ``epochs`` (the numbers of one run through), the others stop. None:
    all train to the end. The study takes 12 of 30 (StudySettings.game_restart_epochs:
    on its crossing data the choice at 12 was the final one for 6 seeds of 6); on
    positions-only outside data it was not (2 of 3 candidates differ on the dt 0.2
    crossing: docs/game_cost.md), hence no early choice by default."""
    control_noise: float = 0.0
    """The demonstrated controls are scored as observed with Gaussian noise of this std,
    a fraction of the training controls' std (0: the plain equilibrium likelihood). It
    bounds the penalty of a control the learned equilibrium calls nearly impossible."""
    likelihood_trains_dynamics: bool = False
    """Whether the likelihood's gradient reaches the learned dynamics (through the
    expansion's Jacobians). False: the dynamics are trained by the dynamics loss alone."""
    dynamics_warmup: int = 400
    """Latent controls: full-batch steps fitting the dynamics to the transitions alone
    before the cost joins (stops early below a loss of 1e-3). The per-row latent
    controls of the earlier design got one Adam step per epoch and never became
    consistent (3-unicycle state-only data: dynamics loss 0.37, test ADE 3.4)."""
    clip: float = 1.0
    """Global gradient-norm clipping."""
    seed: int = 0
    """Seed of the initialisation and the batch order."""
    recovery_lr_factor: float = 0.3
    """The step is multiplied by this when an epoch is replayed after a non-finite state."""
    max_recoveries: int = 1
    """Replays before training stops with a NonFiniteError."""

    def __post_init__(self) -> None:
        check_types(self)  # declared types, Literal choices, every float finite
        if self.dynamics not in ("auto", "known", "learned"):
            raise InvalidValueError(f"dynamics must be one of auto, known, learned, got "
                                    f"{self.dynamics!r}")
        # (name, lowest value, whether the lowest is allowed)
        bounds = (("epochs", 0, True), ("batch_size", 1, True), ("restarts", 1, True),
                  ("temperature", 0, False), ("lr", 0, False), ("embedding_lr", 0, False),
                  ("clip", 0, False), ("embedding_weight", 0, True),
                  ("dynamics_weight", 0, True), ("control_noise", 0, True),
                  ("max_recoveries", 0, True), ("dynamics_warmup", 0, True),
                  ("dynamics_hidden", 1, True), ("window", 1, True),
                  ("restart_epochs", 1, True))
        for name, low, closed in bounds:
            v = getattr(self, name)
            if v is not None and not (v >= low if closed else v > low):
                raise InvalidValueError(f"{name} must be {'>=' if closed else '>'} {low}, "
                                        f"got {v}")
        if not 0 < self.recovery_lr_factor <= 1:
            raise InvalidValueError(f"recovery_lr_factor must be in (0, 1], got "
                                    f"{self.recovery_lr_factor}")
