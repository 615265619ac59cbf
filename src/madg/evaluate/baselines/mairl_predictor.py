"""MA-IRL on data sets: the demonstrations and the game of a data set, and MA-IRL as an
online predictor of the evaluation protocol (:class:`MAIRLPredictor`): fit each
episode's agents' weights (and goals) to the observed steps, then continue the game
with them as the oracle does with the true ones. The algorithm is in
:mod:`madg.evaluate.baselines.mairl`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.data.scenarios import data_game
from madg.errors import InvalidValueError
from madg.evaluate.baselines.behaviour_cloning import inverse_controls
from madg.evaluate.baselines.mairl import (
    Demonstrations,
    GameBuilder,
    MAIRLSettings,
    RolloutSettings,
    mairl,
)
from madg.evaluate.baselines.oracle import (
    continue_game,
    control_effort,
    generation_noise,
    joint_states,
    receding_window,
)
from madg.evaluate.protocol import PredictionInfo
from madg.game.game import Game


# ---- data sets -------------------------------------------------------------------------
def dataset_game_builder(
    data: Dataset, episodes: Tensor | None = None, horizon: int | None = None
) -> GameBuilder:
    """MA-IRL's game builder for ``episodes`` (default the first) of a data set: the
    data's game (:func:`madg.data.scenarios.data_game`, reference and fixed control
    effort included) with
    the weights and goals MA-IRL proposes, one problem per episode. ``horizon`` defaults
    to the data's re-planning window for receding-horizon data, else the episode length.
    """
    index = torch.zeros(1, dtype=torch.long) if episodes is None else episodes
    window = receding_window(data)
    H = horizon if horizon is not None else (data.horizon if window is None else window)

    def make(weights: Tensor, goals: Tensor | None) -> Game:
        return data_game(data, index, horizon=H, weights=weights, goals=goals)

    return make


def dataset_demonstrations(data: Dataset, episodes: Tensor | None = None) -> Demonstrations:
    """The episodes (default all) of a data set as the demonstrations of one inverse
    problem (they must share their initial state, as the prior work's data do)."""
    d = data if episodes is None else data.subset(episodes)
    controls = d.controls
    if controls is None:
        controls = inverse_controls(d.states, d.dynamics, d.dt)
    return Demonstrations(joint_states(d.states).unsqueeze(0),
                          joint_states(controls.to(d.states)).unsqueeze(0))


# ---- the protocol's predictor -----------------------------------------------------------
def prior_goals(data: Dataset, observed: Tensor, split: str = "train") -> Tensor:
    """A goal guess (E, N, 2) for agents observed for k steps (E, k+1, N, n): ahead of
    the last observed position in the direction of the last observed motion, at the
    median distance the ``split``'s agents still travelled from step k to their final
    positions (observable trajectories only, no private parameters).

    A goal-distance cost pulls with the same force however far the goal is, so a short
    prefix shows the goal's direction but hardly its distance: that comes from the
    training population (without one, the constant-velocity distance to step T)."""
    k = observed.shape[1] - 1
    p = observed[:, -1, :, 0:2]
    ref = data.split_subset(split) if split != "all" else data
    if ref.num_episodes > 0:
        at = min(k, ref.horizon)
        left = (ref.states[:, -1, :, 0:2] - ref.states[:, at, :, 0:2]).norm(dim=-1)
        dist: Tensor = left.median().to(observed)
    else:  # no population: as far as the last observed speed goes in the episode's time
        speed = (p - observed[:, -2, :, 0:2]).norm(dim=-1, keepdim=True) / data.dt
        dist = speed * data.dt * (data.horizon - k)
    step = p - observed[:, -2, :, 0:2]
    far = p - observed[:, 0, :, 0:2]
    d = torch.where(step.norm(dim=-1, keepdim=True) > 1e-9, step, far)
    unit = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return p + dist * unit


def prior_start(data: Dataset, observed: Tensor) -> tuple[Tensor, Tensor] | None:
    """The inverse games' empirical prior (:func:`madg.inverse.known.empirical_prior`,
    the training split's true parameters with each goal in its agent's initial frame) as
    MA-IRL's start for agents observed for k steps (E, k+1, N, n): its mean goal placed
    in each agent's initial frame (E, N, 2) and its mean weights exp(mean log w)
    (E, N, K); None where the data set has no known scenario or no training parameters."""
    from madg.errors import DataError
    from madg.inverse.known import empirical_prior
    from madg.inverse.prior import from_frame, initial_frames

    k = observed.shape[1] - 1
    try:
        prior = empirical_prior(data, k)
    except DataError:
        return None
    obs = observed.to(torch.float64)
    origin, axis = initial_frames(obs, torch.isfinite(obs).all(-1), data.dynamics)
    E, _, N, _ = observed.shape
    mean = prior.mean.to(torch.float64)
    goals = from_frame(mean[:2].expand(E, N, 2), origin, axis)
    weights = mean[2:].exp().expand(E, N, -1).clone()
    return goals.to(observed), weights.to(observed)


@dataclass(frozen=True, eq=False)
class MAIRLPredictor:
    """MA-IRL as an online predictor: for each episode, fit its agents' weights (and
    goals) to the observed steps 0..k (one demonstration per episode; all episodes are
    independent problems, solved as one batch), then continue the game with the fitted
    parameters from step k, as the oracle does with the true ones.

    ``data`` supplies only the scenario, dynamics, time step and settings (its true
    parameters are used only with ``goals="true"``).
    """

    data: Dataset
    settings: MAIRLSettings = field(
        default_factory=lambda: MAIRLSettings(
            iterations=30,
            schedule="simultaneous",
            rollout=RolloutSettings(mode="closed_loop", rollouts=10, control_noise=None),
        )
    )
    goals: str = "learn"
    """"learn" (the extension, started at the prior goal of :func:`prior_goals`), "prior"
    (plain MA-IRL given that goal: the prior work's blind spot) or "true" (plain MA-IRL
    given the true goals: privileged)."""
    initial_weights: tuple[float, ...] | None = None
    """Starting weights of every agent (default: the prior's, else all ones)."""
    start: str = "prior"
    """Where the goals and weights start: "prior" (the inverse games' empirical prior of
    the training split, :func:`prior_start`; the heading rule where the data set has no
    training parameters) or "heading" (:func:`prior_goals` and ``initial_weights``)."""
    match_data: bool = True
    """Sample the model's rollouts as the data were generated (mode, window, noise, read
    from the data's settings) instead of as ``settings.rollout`` says."""

    def __post_init__(self) -> None:
        if self.goals not in ("learn", "prior", "true"):
            raise InvalidValueError(f"unknown goals {self.goals!r}; choose learn, prior or true")
        if self.start not in ("prior", "heading"):
            raise InvalidValueError(f"unknown start {self.start!r}; choose prior or heading")

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        E, k1, N, n = observed.shape
        k = k1 - 1
        controls = info.controls
        if controls is None:
            controls = inverse_controls(observed, info.dynamics, info.dt)
        demos = Demonstrations(joint_states(observed).unsqueeze(1),
                               joint_states(controls.to(observed)).unsqueeze(1))
        window = receding_window(self.data)
        make = dataset_game_builder(self.data, info.episodes)
        episodes = info.episodes

        start = prior_start(self.data, observed) if self.start == "prior" else None
        goals: Tensor | None = None
        if "goal" in self.data.params:
            if self.goals == "true":
                goals = self.data.params["goal"][episodes].to(observed)
            else:
                goals = start[0] if start is not None else prior_goals(self.data, observed)
        K = int(self.data.params["weights"].shape[-1]) if "weights" in self.data.params else 3
        init = list(self.initial_weights or (1.0,) * K)
        fixed = self.settings.fixed_features
        effort = control_effort(self.data)
        if K == 3 and effort > 0 and self.data.scenario != "maxent-madg":
            # The scenario's fixed control-effort regulariser is known, not private.
            init.append(effort)
            fixed = (*fixed, "control_effort")
        w0 = torch.tensor(init, dtype=observed.dtype).expand(E, N, -1).clone()
        if start is not None and self.initial_weights is None and start[1].shape[-1] == K:
            w0[..., :K] = start[1]
        rollout = self.settings.rollout
        if self.match_data:
            noise, tau = generation_noise(self.data)
            rollout = replace(rollout, mode="closed_loop" if window is None else "receding",
                              window=window or rollout.window, control_noise=noise,
                              temperature=tau if tau is not None else rollout.temperature)
        learn_goals = self.goals == "learn" and goals is not None
        s = replace(self.settings, learn_goals=learn_goals, rollout=rollout, fixed_features=fixed)
        res = mairl(demos, make, w0, s, initial_goals=goals)
        fitted_goals = res.goals if res.goals is not None else goals
        game = make(res.weights, fitted_goals)
        x = continue_game(game, joint_states(observed[:, -1]), k, info.steps, window,
                          rollout.solver)
        return x.reshape(E, info.steps, N, n)
