"""The known-features inverse game of a data set made by a known scenario: its game
builder, prior and observations, and per-(episode, agent) estimates beside the truth."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from madg.data.dataset import TRAIN, Dataset
from madg.data.scenarios import data_game
from madg.errors import DataError, InvalidValueError
from madg.evaluate import metrics as M
from madg.inverse.fit import GameBuilder, InverseResult, InverseSettings, fit_private_parameters
from madg.inverse.prior import ParameterPrior, fit_prior, initial_frames, to_frame

#: Scenarios whose games madg rebuilds from per-agent goals and weights.
KNOWN_SCENARIOS = ("crossing", "circle")


def check_known(data: Dataset) -> None:
    """Raise DataError unless the data set was made by a scenario with known features."""
    if data.scenario not in KNOWN_SCENARIOS or "goal" not in data.params or (
        "weights" not in data.params
    ):
        raise DataError(
            f"the {data.scenario!r} data set has no known scenario with goals and weights "
            f"(known: {', '.join(KNOWN_SCENARIOS)}); for such data the learned model "
            "(madg train) is the way"
        )
    if data.dynamics not in ("double_integrator", "unicycle"):
        raise DataError(f"known-features inverse games need built-in dynamics, got "
                        f"{data.dynamics!r}")


def builder_for(data: Dataset) -> GameBuilder:
    """``builder(weights (B, N, K), goals (B, N, 2)) -> Game`` of the data set's scenario."""
    check_known(data)

    def build(weights: Tensor, goals: Tensor) -> object:
        index = torch.zeros(weights.shape[0], dtype=torch.long)
        return data_game(data, index, weights=weights, goals=goals)

    return build  # type: ignore[return-value]


#: The scenario settings' weight ranges, by weight name (the start without training data).
_WEIGHT_RANGES = {"goal_distance": "goal_weight", "inverse_distance": "inverse_distance_weight",
                  "acceleration_norm": "acceleration_weight"}


def prior_weights(data: Dataset) -> Tensor:
    """(N, K) prior mean of the weights: the training split's mean; without training
    episodes the midpoints of the scenario settings' weight ranges (else ones): the
    truths of the episodes to predict are never read."""
    w = data.params["weights"]
    train = data.split == TRAIN
    if bool(train.any()):
        return w[train].mean(0)
    cfg = data.generation.config if data.generation is not None else None
    mid = []
    for name in data.weight_names:
        r = getattr(cfg, _WEIGHT_RANGES.get(name, ""), None)
        mid.append(0.5 * (float(r[0]) + float(r[1])) if isinstance(r, list | tuple) else 1.0)
    return torch.tensor(mid, dtype=w.dtype).expand(w.shape[1], -1).clone()


def has_train_params(data: Dataset) -> bool:
    """Whether the data hold the parameters of at least 2 training episodes (enough for
    an empirical prior)."""
    return int((data.split == TRAIN).sum()) >= 2 and "goal" in data.params and (
        "weights" in data.params)


def empirical_prior(
    data: Dataset,
    observed: int,
    positions: bool = False,
    noise: float = 0.0,
    missing: float = 0.0,
    seed: int = 0,
    floor: float = 0.02,
    min_speed: float = 1e-3,
) -> ParameterPrior:
    """The empirical prior (:mod:`madg.inverse.prior`) of the TRAINING episodes' true goals
    and weights, with each goal in its agent's initial frame computed from observations of
    the training episodes made as the fitted ones are (``observed`` steps, positions,
    noise, missing; seed ``seed + 1``), so the frames follow the same rule. Only the
    training split's parameters are read; DataError if there are fewer than 2."""
    check_known(data)
    if not has_train_params(data):
        raise DataError(
            f"the {data.scenario!r} data set has no training episodes with parameters "
            "for an empirical prior; fit without it (madg infer --prior none)"
        )
    train = torch.nonzero(data.split == TRAIN).flatten()
    obs = observations(data, train, observed, positions, noise, missing, seed + 1)
    obs = obs.to(torch.float64)
    origin, axis = initial_frames(obs, torch.isfinite(obs).all(-1), data.dynamics, min_speed)
    goals = data.params["goal"][train].to(torch.float64)
    return fit_prior(to_frame(goals, origin, axis), data.params["weights"][train], floor)


def observations(
    data: Dataset,
    episodes: Tensor,
    observed: int,
    positions: bool = False,
    noise: float = 0.0,
    missing: float = 0.0,
    seed: int = 0,
) -> Tensor:
    """Observations (E, k+1, N, d) of steps 0..k of ``episodes``: full states (d = n) or
    positions (d = 2), with Gaussian noise of std ``noise`` and a fraction ``missing`` of
    (step >= 2, agent) entries set to NaN (missing)."""
    if not 1 <= observed <= data.horizon:
        raise InvalidValueError(f"--observed must satisfy 1 <= k <= T={data.horizon}, got "
                                f"{observed}")
    x = data.states[episodes, : observed + 1].clone()
    if positions:
        x = x[..., :2]
    g = torch.Generator().manual_seed(seed)
    if noise > 0:
        x = x + noise * torch.randn(x.shape, generator=g, dtype=x.dtype)
    if missing > 0:
        drop = torch.rand(x.shape[:3], generator=g) < missing
        drop[:, :2] = False
        x[drop] = float("nan")
    return x


@dataclass(frozen=True)
class Recovery:
    """Estimates against the truth, per (episode, agent).

    Attributes:
        goal_error: (E, N) distance (m) between estimated and true goals.
        weight_cosine: (E, N) cosine between estimated and true weights.
        weight_ratio: (E, N, K) estimated / true weights.
    """

    goal_error: Tensor
    weight_cosine: Tensor
    weight_ratio: Tensor


def recovery(result: InverseResult, data: Dataset, episodes: Tensor) -> Recovery:
    """Compare a fit with the data's true goals and weights."""
    g, w = data.params["goal"][episodes], data.params["weights"][episodes]
    return Recovery(
        goal_error=(result.goals - g).norm(dim=-1),
        weight_cosine=M.cosine_similarity(result.weights, w),
        weight_ratio=result.weights / w,
    )


def fit_dataset(
    data: Dataset,
    episodes: Tensor,
    observed: Tensor,
    settings: InverseSettings | None = None,
    prior: ParameterPrior | None | str = "auto",
) -> InverseResult:
    """Fit the private parameters of ``episodes`` of a known-scenario data set from
    observations (E, k+1, N, d) of them (see :func:`observations`).

    ``prior``: a :class:`ParameterPrior`, None (none), or "auto": the training split's
    :func:`empirical_prior` (noiseless observations of the same kind and k) when
    ``settings.empirical_prior`` is on and the data hold training parameters, else none.
    """
    settings = settings or InverseSettings()
    check_known(data)
    if observed.shape[0] != episodes.numel() or observed.shape[2] != data.num_agents:
        raise InvalidValueError(
            f"observations must be (E={episodes.numel()}, k+1, N={data.num_agents}, d), "
            f"got {tuple(observed.shape)}"
        )
    if isinstance(prior, str):
        if prior != "auto":
            raise InvalidValueError(f"prior must be a ParameterPrior, None or 'auto', got "
                                    f"{prior!r}")
        prior = None
        if settings.empirical_prior and has_train_params(data):
            prior = empirical_prior(data, observed.shape[1] - 1, observed.shape[-1] == 2,
                                    floor=settings.prior_floor,
                                    min_speed=settings.frame_min_speed)
    return fit_private_parameters(builder_for(data), observed, data.dt, data.dynamics,
                                  prior_weights(data), settings, prior=prior)
