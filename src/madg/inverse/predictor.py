"""The inverse game as a predictor of the evaluation protocol: "inverse game (known
features)". Fit every agent's goal and weights on the observed steps 0..k, solve the game
with the estimates from x_k over the remaining steps, and return its mean path."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.data.scenarios import data_game
from madg.errors import ShapeError
from madg.evaluate.baselines.oracle import continue_game, joint_states
from madg.evaluate.protocol import PredictionInfo
from madg.inverse.fit import InverseResult, InverseSettings
from madg.inverse.known import check_known, fit_dataset

#: The name the evaluation reports.
METHOD = "inverse game (known features)"


@dataclass(frozen=True, eq=False)
class InversePredictor:
    """Known-features inverse game predictor for the episodes of ``data`` (the Dataset
    given to :func:`madg.evaluate.protocol.evaluate_predictor`; only its scenario, prior
    and settings are used, never the true parameters of the predicted episodes).

    ``last`` (a one-element list) keeps the latest fit, for reporting."""

    data: Dataset
    settings: InverseSettings = field(default_factory=InverseSettings)
    last: list[InverseResult] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_known(self.data)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        if observed.shape[2:] != self.data.states.shape[2:]:
            raise ShapeError(
                f"observed states must be (E, k+1, N={self.data.num_agents}, "
                f"n={self.data.state_dim}), got {tuple(observed.shape)}"
            )
        result = fit_dataset(self.data, info.episodes, observed, self.settings)
        self.last[:] = [result]
        k = info.observed
        game = data_game(self.data, info.episodes, weights=result.weights,
                             goals=result.goals)
        x = continue_game(game, joint_states(observed[:, -1].to(torch.float64)), k,
                          info.steps, None, self.settings.solver)
        return x.reshape(*x.shape[:2], *observed.shape[2:])
