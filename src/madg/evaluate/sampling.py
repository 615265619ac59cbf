"""Best-of-K metrics for methods that predict several futures.

A sampling method returns S predicted futures per episode, (E, S, T-k, N, n); the
trajectory-prediction literature scores it by the best of them (Gupta et al. 2018,
Social GAN, Sec. 4): min-ADE_K and min-FDE_K. "Joint" picks, per episode, the one
sample with the lowest scene error (the same sample for every agent, the honest
choice for interacting agents); "marginal" lets each agent pick its own best sample.
min-FDE picks by the final error alone. The per-episode values feed the bootstrap of
:mod:`madg.evaluate.statistics`; their means are the usual figures (the mean of
:func:`episode_min_ade` equals :func:`madg.evaluate.metrics.min_ade`).

Any method works: a :class:`Sampler` is ``sample(observed, info, samples) ->
(E, S, T-k, N, n)`` (madg's ECE samples, the K-mode forecaster, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import NonFiniteError, ShapeError
from madg.evaluate import metrics as M
from madg.evaluate.protocol import (
    EvaluationSettings,
    PredictionInfo,
    check_observed,
    observe,
    select_split,
)


class Sampler(Protocol):
    """``sample(observed (E, k+1, N, n), info, samples) -> (E, S, T-k, N, n)``."""

    def sample(self, observed: Tensor, info: PredictionInfo, samples: int) -> Tensor: ...


def _sample_errors(samples: Tensor, target: Tensor, position: M.Position) -> Tensor:
    if samples.ndim != 5 or samples.shape[:1] + samples.shape[2:] != target.shape:
        raise ShapeError(
            f"samples must be (E, S, T, N, n) matching target (E, T, N, n), got "
            f"{tuple(samples.shape)} and {tuple(target.shape)}"
        )
    return M.position_errors(samples, target.unsqueeze(1).expand_as(samples), position)


def episode_min_ade(samples: Tensor, target: Tensor, joint: bool = True,
                    position: M.Position = (0, 1)) -> Tensor:
    """Best-of-S ADE (E,) of each episode (averaged over its agents)."""
    per_agent = _sample_errors(samples, target, position).mean(dim=2)  # (E, S, N)
    if joint:
        return per_agent.mean(-1).amin(1)
    return per_agent.amin(1).mean(-1)


def episode_min_fde(samples: Tensor, target: Tensor, joint: bool = True,
                    position: M.Position = (0, 1)) -> Tensor:
    """Best-of-S FDE (E,) of each episode (averaged over its agents)."""
    final = _sample_errors(samples, target, position)[:, :, -1]  # (E, S, N)
    if joint:
        return final.mean(-1).amin(1)
    return final.amin(1).mean(-1)


def min_ade(samples: Tensor, target: Tensor, joint: bool = True,
            position: M.Position = (0, 1)) -> Tensor:
    """min-ADE_S (0-d) over episodes."""
    return episode_min_ade(samples, target, joint, position).mean()


def min_fde(samples: Tensor, target: Tensor, joint: bool = True,
            position: M.Position = (0, 1)) -> Tensor:
    """min-FDE_S (0-d) over episodes."""
    return episode_min_fde(samples, target, joint, position).mean()


@dataclass(frozen=True)
class SampleEvaluation:
    """Best-of-S figures of a sampling method on one split.

    Attributes:
        method: the method's name.
        observed: k.
        samples: (E, S, T-k, N, n) the predicted futures.
        target: (E, T-k, N, n) the data's.
        min_ade, min_fde: joint best-of-S (m).
        min_ade_marginal, min_fde_marginal: per-agent best-of-S (m).
        episode_min_ade, episode_min_fde: (E,) joint per episode (for the bootstrap).
    """

    method: str
    observed: int
    samples: Tensor
    target: Tensor
    min_ade: float
    min_fde: float
    min_ade_marginal: float
    min_fde_marginal: float
    episode_min_ade: Tensor
    episode_min_fde: Tensor


def evaluate_samples(sampler: Sampler, data: Dataset, samples: int,
                     settings: EvaluationSettings | None = None,
                     method: str = "") -> SampleEvaluation:
    """The protocol of :func:`madg.evaluate.protocol.evaluate_predictor` for a sampling
    method: observe steps 0..k of the split's episodes, draw ``samples`` futures each,
    and score the best of them."""
    settings = settings or EvaluationSettings()
    check_observed(settings.observed, data.horizon)
    index = select_split(data, settings.split)
    size = settings.batch_size or int(index.numel())
    parts = []
    for chunk in torch.split(index, size):
        obs, info = observe(data, settings.observed, chunk)
        out = sampler.sample(obs, info, samples)
        want = (int(chunk.numel()), samples, info.steps, data.num_agents, data.state_dim)
        if tuple(out.shape) != want:
            raise ShapeError(f"{method or 'sampler'} returned {tuple(out.shape)}; expected "
                             f"(E, S, T-k, N, n) = {want}")
        if not torch.isfinite(out).all():
            raise NonFiniteError(f"{method or 'sampler'} sampled NaN or inf states")
        parts.append(out.to(data.states))
    pred = torch.cat(parts)
    target = data.states[index, settings.observed + 1 :]
    ea, ef = episode_min_ade(pred, target), episode_min_fde(pred, target)
    return SampleEvaluation(
        method=method,
        observed=settings.observed,
        samples=pred,
        target=target,
        min_ade=float(ea.mean()),
        min_fde=float(ef.mean()),
        min_ade_marginal=float(min_ade(pred, target, joint=False)),
        min_fde_marginal=float(min_fde(pred, target, joint=False)),
        episode_min_ade=ea,
        episode_min_fde=ef,
    )
