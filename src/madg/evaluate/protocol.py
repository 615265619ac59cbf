"""The evaluation protocol: observe the first k steps of each episode, predict the rest.

For every episode of the evaluated split (the test split by default, where every agent
is new to a learned model) a predictor sees the states of steps 0..k (and the controls
of steps 0..k-1 where the data has them) and returns the states of steps k+1..T. The
metrics of :mod:`madg.evaluate.metrics` then compare the predicted part with the data's
same steps; the data's own collision rate, goal-reach rate and minimum-distance
distribution over those steps are reported beside the prediction's.

A predictor is any callable

    predict(observed (E, k+1, N, n), info: PredictionInfo) -> (E, T-k, N, n)

so the baselines of :mod:`madg.evaluate.baselines` and madg's trained model
(:class:`madg.learn.predictor.MADGPredictor`, which fits the new agents' embeddings on
steps 0..k) plug in alike and are scored by one path, :func:`evaluate_predictor`;
predictions made elsewhere (the learned cost in the solver, in-sample rollouts) are
scored with :func:`evaluate_predictions` on their steps k+1..T.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import torch
from torch import Tensor

from madg.data.dataset import SPLIT_NAMES, Dataset
from madg.errors import DataError, InvalidValueError, NonFiniteError, ShapeError
from madg.evaluate import metrics as M
from madg.solve.ilq import SolverSettings

#: The collision radius when neither the settings nor the data name one (MaxEnt-MADG's).
DEFAULT_RADIUS = 0.25


@dataclass(frozen=True)
class PredictionInfo:
    """What a predictor knows besides the observed states.

    Attributes:
        observed: k; the observed states are those of steps 0..k.
        steps: T - k, the number of states to predict (steps k+1..T).
        dt: time step in seconds.
        dynamics: the agents' dynamics name ("double_integrator", "unicycle", "unknown").
        scenario: the data set's scenario name.
        episodes: (E,) indices of these episodes in the Dataset given to
            :func:`evaluate_predictor` (so a predictor built from that Dataset, like the
            oracle, can find their private parameters).
        controls: (E, k, N, m) the controls of steps 0..k-1, or None if not recorded.
        settings: the data set's generating settings.
        agent_ids: (E, N) the agents' identities, or None (anonymous agents).
    """

    observed: int
    steps: int
    dt: float
    dynamics: str
    scenario: str
    episodes: Tensor
    controls: Tensor | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    agent_ids: Tensor | None = None


class Predictor(Protocol):
    """``predict(observed (E, k+1, N, n), info) -> (E, T-k, N, n)``: the states of steps
    k+1..T from those of steps 0..k."""

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor: ...


@dataclass(frozen=True)
class EvaluationSettings:
    """Settings of :func:`evaluate_predictor`."""

    observed: int = 10
    """k: the states of steps 0..k are observed, those of steps k+1..T predicted."""
    split: str = "test"
    """Episodes to evaluate on: "test" (held-out agents), "val", "train" (in-sample) or "all"."""
    radius: float | None = None
    """Agent radius r: two agents closer than 2r collide. None: the data's settings["radius"],
    else 0.25 (MaxEnt-MADG's)."""
    goal_threshold: float = 0.5
    """An agent has reached its goal when it ends within this distance (m) of it."""
    bins: int = 20
    """Bins of the minimum-distance histograms."""
    batch_size: int | None = None
    """Episodes per predictor call (None: all at once)."""

    def __post_init__(self) -> None:
        if self.split not in (*SPLIT_NAMES, "all"):
            raise InvalidValueError(f"unknown split {self.split!r}; choose train, val, test or all")
        if self.radius is not None and not self.radius >= 0:
            raise InvalidValueError(f"radius must be >= 0, got {self.radius}")
        if not self.goal_threshold > 0:
            raise InvalidValueError(f"goal_threshold must be > 0, got {self.goal_threshold}")
        if self.bins < 1 or (self.batch_size is not None and self.batch_size < 1):
            raise InvalidValueError("bins and batch_size must be >= 1")


@dataclass(frozen=True)
class Evaluation:
    """Metrics of one method's predictions of steps k+1..T (see :mod:`metrics`).

    Attributes:
        method: the method's name.
        observed: k.
        predicted: (E, T-k, N, n) the predicted states.
        target: (E, T-k, N, n) the data's states of the same steps.
        ade, fde: joint displacement errors (m).
        ade_per_agent, fde_per_agent: per agent (N entries).
        error_by_horizon: mean position error per step ahead (T-k entries).
        collision_rate, data_collision_rate: fraction of episodes with a collision in the
            prediction and in the data (None for one agent).
        goal_reach_rate, data_goal_reach_rate: fraction of agents ending within the
            threshold of their goals (None without goals in the data).
        min_distance, data_min_distance: (E,) smallest inter-agent distance per episode
            (None for one agent).
        min_distance_w1: Wasserstein-1 distance of the two min-distance distributions (m).
        histogram: the two min-distance histograms on common bins.
        runtime_s: wall-clock seconds the predictions took.
    """

    method: str
    observed: int
    predicted: Tensor
    target: Tensor
    ade: float
    fde: float
    ade_per_agent: tuple[float, ...]
    fde_per_agent: tuple[float, ...]
    error_by_horizon: tuple[float, ...]
    collision_rate: float | None
    data_collision_rate: float | None
    goal_reach_rate: float | None
    data_goal_reach_rate: float | None
    min_distance: Tensor | None
    data_min_distance: Tensor | None
    min_distance_w1: float | None
    histogram: M.Histogram | None
    runtime_s: float = math.nan

    @property
    def num_episodes(self) -> int:
        return int(self.predicted.shape[0])

    def metrics(self) -> dict[str, Any]:
        """The scalar and per-agent / per-step metrics, JSON-serialisable."""
        out: dict[str, Any] = {
            "method": self.method,
            "observed": self.observed,
            "episodes": self.num_episodes,
            "ade": self.ade,
            "fde": self.fde,
            "ade_per_agent": list(self.ade_per_agent),
            "fde_per_agent": list(self.fde_per_agent),
            "error_by_horizon": list(self.error_by_horizon),
            "collision_rate": self.collision_rate,
            "data_collision_rate": self.data_collision_rate,
            "goal_reach_rate": self.goal_reach_rate,
            "data_goal_reach_rate": self.data_goal_reach_rate,
            "min_distance_w1": self.min_distance_w1,
            "runtime_s": self.runtime_s,
        }
        if self.histogram is not None:
            out["min_distance_histogram"] = {
                "edges": self.histogram.edges.tolist(),
                "predicted": self.histogram.predicted.tolist(),
                "data": self.histogram.data.tolist(),
            }
        return out


# ---- protocol steps -------------------------------------------------------------------
def check_observed(observed: int, horizon: int) -> None:
    """Raise DataError unless 1 <= k < T (at least one step observed and one predicted)."""
    if not 1 <= observed < horizon:
        raise DataError(
            f"observed steps k={observed} must be in 1..{horizon - 1}: the episodes have "
            f"T={horizon} steps and at least one must be left to predict"
        )


def select_split(data: Dataset, split: str) -> Tensor:
    """Indices (E,) of the episodes of ``split`` ("train", "val", "test" or "all");
    DataError if there are none."""
    if split == "all":
        index = torch.arange(data.num_episodes)
    elif split in SPLIT_NAMES:
        index = torch.nonzero(data.split == SPLIT_NAMES[split]).flatten()
    else:
        raise DataError(f"unknown split {split!r}; choose train, val, test or all")
    if index.numel() == 0:
        raise DataError(
            f"the {split} split of the {data.scenario!r} data set is empty "
            f"({data.num_episodes} episodes in all)"
        )
    return index


def observe(data: Dataset, observed: int, episodes: Tensor | None = None) -> tuple[Tensor,
                                                                                   PredictionInfo]:
    """The observed states (E, k+1, N, n) of ``episodes`` (default all) and their info."""
    check_observed(observed, data.horizon)
    index = torch.arange(data.num_episodes) if episodes is None else episodes
    controls = None if data.controls is None else data.controls[index, :observed]
    info = PredictionInfo(
        observed=observed,
        steps=data.horizon - observed,
        dt=float(data.dt),
        dynamics=data.dynamics,
        scenario=data.scenario,
        episodes=index,
        controls=controls,
        settings=data.settings,
        agent_ids=None if data.agent_ids is None else data.agent_ids[index],
    )
    return data.states[index, : observed + 1], info


def predict(
    predictor: Predictor,
    data: Dataset,
    observed: int,
    episodes: Tensor | None = None,
    batch_size: int | None = None,
    name: str = "predictor",
) -> Tensor:
    """Run ``predictor`` on ``episodes`` (default all) of ``data``, ``batch_size`` episodes
    per call; returns the validated predictions (E, T-k, N, n)."""
    index = torch.arange(data.num_episodes) if episodes is None else episodes
    size = batch_size or max(int(index.numel()), 1)
    parts = []
    for chunk in torch.split(index, size):
        obs, info = observe(data, observed, chunk)
        out = predictor(obs, info)
        want = (int(chunk.numel()), info.steps, data.num_agents, data.state_dim)
        if not isinstance(out, Tensor) or tuple(out.shape) != want:
            got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise ShapeError(f"{name} returned {got}; expected (E, T-k, N, n) = {want}")
        if not torch.isfinite(out).all():
            raise NonFiniteError(f"{name} predicted NaN or inf states")
        parts.append(out.to(data.states))
    return torch.cat(parts, dim=0)


def collision_radius(data: Dataset, radius: float | None = None) -> float:
    """The radius to count collisions with: ``radius``, else the generating scenario's
    (:mod:`madg.data.spec`), else the data's settings' "radius" (imported data record
    the one they were given), else 0.25."""
    if radius is not None:
        return float(radius)
    spec = data.generation
    if spec is not None:
        return spec.radius
    r = data.settings.get("radius")
    return float(r) if isinstance(r, int | float) and not isinstance(r, bool) else DEFAULT_RADIUS


def evaluate_predictions(
    predicted: Tensor,
    data: Dataset,
    observed: int,
    settings: EvaluationSettings | None = None,
    method: str = "",
    runtime_s: float = math.nan,
) -> Evaluation:
    """Metrics of predictions (E, T-k, N, n) of steps k+1..T of the episodes of ``data``
    (all of them, in order: pass ``data.subset(index)`` for a split)."""
    settings = settings or EvaluationSettings(observed=observed)
    check_observed(observed, data.horizon)
    target = data.states[:, observed + 1 :]
    if tuple(predicted.shape) != tuple(target.shape):
        raise ShapeError(
            f"predictions must be (E, T-k, N, n) = {tuple(target.shape)}, got "
            f"{tuple(predicted.shape)}"
        )
    predicted = predicted.to(target)
    err = M.position_errors(predicted, target)
    collision: tuple[float | None, float | None] = (None, None)
    md = dmd = hist = None
    w1 = None
    if data.num_agents >= 2:
        r = collision_radius(data, settings.radius)
        collision = (float(M.collision_rate(predicted, r)), float(M.collision_rate(target, r)))
        md, dmd = M.min_distances(predicted), M.min_distances(target)
        w1 = float(M.wasserstein_1(md, dmd))
        hist = M.histogram_pair(md, dmd, bins=settings.bins)
    reach: tuple[float | None, float | None] = (None, None)
    if "goal" in data.params:
        goals = data.params["goal"]
        reach = (
            float(M.goal_reach_rate(predicted, goals, settings.goal_threshold)),
            float(M.goal_reach_rate(target, goals, settings.goal_threshold)),
        )
    return Evaluation(
        method=method,
        observed=observed,
        predicted=predicted,
        target=target,
        ade=float(err.mean()),
        fde=float(err[:, -1].mean()),
        ade_per_agent=tuple(err.mean(dim=(0, 1)).tolist()),
        fde_per_agent=tuple(err[:, -1].mean(dim=0).tolist()),
        error_by_horizon=tuple(err.mean(dim=(0, 2)).tolist()),
        collision_rate=collision[0],
        data_collision_rate=collision[1],
        goal_reach_rate=reach[0],
        data_goal_reach_rate=reach[1],
        min_distance=md,
        data_min_distance=dmd,
        min_distance_w1=w1,
        histogram=hist,
        runtime_s=runtime_s,
    )


def evaluate_predictor(
    predictor: Predictor,
    data: Dataset,
    settings: EvaluationSettings | None = None,
    method: str = "",
) -> Evaluation:
    """The protocol: on the episodes of ``settings.split`` of ``data``, observe steps
    0..k, predict k+1..T with ``predictor`` and compute every metric.

    Raises DataError for an empty split or k outside 1..T-1, ShapeError or
    NonFiniteError for a predictor that returns the wrong shape or non-finite states.
    """
    settings = settings or EvaluationSettings()
    check_observed(settings.observed, data.horizon)
    index = select_split(data, settings.split)
    start = time.perf_counter()
    predicted = predict(predictor, data, settings.observed, index, settings.batch_size,
                        name=method or "predictor")
    runtime = time.perf_counter() - start
    return evaluate_predictions(predicted, data.subset(index), settings.observed, settings,
                                method, runtime)


def one_step_errors(
    predictor: Predictor,
    data: Dataset,
    split: str = "test",
    start: int = 1,
    quantity: str = "position",
) -> Tensor:
    """One-step prediction error: for every t in start..T-1 the predictor sees steps 0..t
    and predicts step t+1; returns the mean error (T-start,) per t, over the split's
    episodes and agents (one predictor call per t), of the ``quantity``: "position" (m)
    or "velocity" (m/s, the planar velocity of the data's dynamics model: a one-step
    position of a double integrator depends only on the known current velocity, so
    the velocity is where a one-step prediction shows its control)."""
    if quantity not in ("position", "velocity"):
        raise InvalidValueError(f"quantity must be 'position' or 'velocity', got {quantity!r}")
    index = select_split(data, split)
    check_observed(start, data.horizon)
    sub = data.subset(index)
    errs = []
    for t in range(start, data.horizon):
        obs, info = observe(sub, t)
        out = predictor(obs, replace(info, steps=1, episodes=index))
        if tuple(out.shape) != (sub.num_episodes, 1, sub.num_agents, sub.state_dim):
            raise ShapeError(f"predictor returned {tuple(out.shape)} for a one-step prediction")
        pred, true = out.to(sub.states), sub.states[:, t + 1 : t + 2]
        if quantity == "velocity":
            pred, true = planar_velocity(sub, pred), planar_velocity(sub, true)
        errs.append(M.position_errors(pred, true).mean())
    return torch.stack(errs)


def planar_velocity(data: Dataset, states: Tensor) -> Tensor:
    """Planar velocities (..., 2) of states (..., n) of ``data``'s dynamics model."""
    from madg.learn.model import velocity_of

    v = velocity_of(data.dynamics, data.dt, states)
    if v is None:
        raise DataError(f"no velocity for the data's dynamics {data.dynamics!r}")
    return v


def learned_cost_predictions(
    model: Any,
    data: Dataset,
    embeddings: Tensor,
    observed: int,
    settings: SolverSettings | None = None,
) -> Tensor:
    """The learned cost plugged into madg's solver: predictions (E, T-k, N, n) of the
    episodes of ``data`` from their states at step k, re-solving at every step a one-step
    game whose agents have the learned cost (embeddings (E, N, d), e.g. fitted online)
    and no terminal cost, and applying its mean (Nash) controls through the model's
    dynamics.

    One step, because the ECE loss makes CostNet the agents' soft state-action cost,
    cost-to-go included (docs/model.md): the one-step game's equilibrium is the learned
    ECE policy, while a longer game would count the future twice."""
    from madg.learn.learned_cost import learned_game
    from madg.solve import simulate_receding

    check_observed(observed, data.horizon)
    E, N = data.num_episodes, data.num_agents
    if tuple(embeddings.shape[:2]) != (E, N):
        raise ShapeError(f"embeddings must be (E={E}, N={N}, d), got {tuple(embeddings.shape)}")
    settings = settings or SolverSettings(temperature=0.0, tolerance=1e-4, max_iterations=50)
    game = learned_game(model, embeddings, horizon=1, terminal="none")
    x_k = data.states[:, observed].reshape(E, -1).to(embeddings.device, torch.float64)
    with torch.no_grad():
        roll = simulate_receding(game, x_k, steps=data.horizon - observed, window=1,
                                 settings=replace(settings, temperature=0.0))
    return roll.states[:, 1:].reshape(E, data.horizon - observed, N, -1)


def check_model_data(model: Any, data: Dataset, run_dir: object = "the run",
                     data_path: object = "the data set") -> None:
    """Raise :class:`DataError` naming both sides when a trained model and a data set do
    not belong together: other agents' state or control sizes, time step or dynamics,
    or (for a joint policy or cost context) another number of agents."""
    spec = model.spec
    problems = []
    if spec.state_dim != data.state_dim:
        problems.append(f"state size {spec.state_dim} vs {data.state_dim}")
    if data.control_dim is not None and spec.control_dim != data.control_dim:
        problems.append(f"control size {spec.control_dim} vs {data.control_dim}")
    if abs(float(spec.dt) - float(data.dt)) > 1e-9:
        problems.append(f"dt {spec.dt:g} s vs {data.dt:g} s")
    if spec.dynamics != data.dynamics and "unknown" not in (spec.dynamics, data.dynamics):
        problems.append(f"dynamics {spec.dynamics!r} vs {data.dynamics!r}")
    if problems:
        raise DataError(f"{run_dir} and {data_path} do not belong together (model vs data): "
                        + ", ".join(problems))
    model.check_agents(data.num_agents)
