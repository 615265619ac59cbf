"""madg's trained model as a predictor of the evaluation protocol.

:class:`MADGPredictor` is a :class:`madg.evaluate.protocol.Predictor` like every
baseline: it sees the states (and controls) of steps 0..k of each episode, fits the new
agents' embeddings on them with the networks frozen (the online adaptation of
:mod:`madg.learn.adapt`), and rolls the model out from step k. So ``madg evaluate``,
``madg run`` and the baselines all go through
:func:`madg.evaluate.protocol.evaluate_predictor`, and the predictor never sees a step
after k.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import InvalidValueError
from madg.learn.adapt import Adaptation, adapt_episodes
from madg.learn.config import LossConfig
from madg.learn.model import MADGModel
from madg.learn.windows import check_compatible, prepare

if TYPE_CHECKING:  # the protocol is structural: learn/ does not import evaluate/
    from madg.evaluate.protocol import PredictionInfo


@dataclass(frozen=True, eq=False)
class MADGPredictor:
    """``predict(observed (E, k+1, N, n), info) -> (E, T-k, N, n)`` with madg's model."""

    model: MADGModel
    """The trained model (networks frozen)."""
    loss: LossConfig | None = None
    """The loss the embeddings are fitted with: the run's training loss
    (``config.loss``); None: the paper's weights."""
    steps: int = 150
    """Adam steps fitting the new agents' embeddings."""
    lr: float = 0.05
    """Adam's step size."""
    seed: int = 0
    """Seed of the fit."""
    embeddings: Literal["fitted", "initial"] = "fitted"
    """"fitted": predict with the embeddings fitted on steps 0..k; "initial": with
    those the fit starts from (the mean embedding: no adaptation, no fit)."""

    def __post_init__(self) -> None:
        if self.steps < 0 or not self.lr > 0:
            raise InvalidValueError(f"steps must be >= 0 and lr > 0, got {self.steps}, {self.lr}")
        if self.embeddings not in ("fitted", "initial"):
            raise InvalidValueError(f"embeddings must be 'fitted' or 'initial', got "
                                    f"{self.embeddings!r}")

    def fit(self, observed: Tensor, info: PredictionInfo) -> Adaptation:
        """The adaptation on the observed steps 0..k: fitted and initial embeddings
        (E, N, d), and predictions of ``info.steps`` steps from step k."""
        E, k1, N, _ = observed.shape
        prefix = Dataset(states=observed, controls=info.controls, params={},
                         split=torch.zeros(E, dtype=torch.long), dt=info.dt,
                         dynamics=info.dynamics, scenario=info.scenario,
                         agent_ids=info.agent_ids)
        check_compatible(self.model.spec, prefix, self.model.any_agents)
        self.model.check_agents(N)
        p = next(self.model.parameters())
        episodes = prepare(prefix, self.model.spec, False, p.dtype, p.device)
        steps = self.steps if self.embeddings == "fitted" else 0
        return adapt_episodes(self.model, episodes, k1 - 1, info.steps, steps, self.lr,
                              self.loss, seed=self.seed)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        ad = self.fit(observed, info)
        pred = ad.predicted if self.embeddings == "fitted" else ad.predicted_initial
        return pred[:, info.observed + 1 :]
