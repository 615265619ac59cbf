"""Uncertainty of the evaluation's figures: bootstrap intervals, seed spread, verdicts.

The unit of resampling is the test episode (its agents interact, so they are not
independent draws): a metric's per-episode values x (E,) are resampled with
replacement R times and the 95 % interval is the percentile interval of the R
resampled means (Efron & Tibshirani 1993, Sec. 13.3). Two methods evaluated on the
same episodes are compared by the *paired* bootstrap: the same resampled episode
indices for both, i.e. the bootstrap of the per-episode differences d = a - b; a
verdict is given only where that interval excludes zero. The spread over training
seeds (:func:`seed_spread`) is reported beside it: the bootstrap measures the test
set's sampling noise for one trained model, the seed spread the training noise.

Everything is vectorised in torch: any leading axes of the values are kept (one
interval per row, e.g. (S, E) per-episode errors of S seeds give S intervals), and one
seeded generator draws the (R, E) index matrix shared by all rows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import torch
from torch import Tensor

from madg.errors import InvalidValueError, ShapeError
from madg.evaluate import metrics as M

#: Bootstrap resamples of the defaults (percentile error of a 95 % bound ~ 0.3 % of it).
DEFAULT_RESAMPLES = 4000


@dataclass(frozen=True)
class Interval:
    """A point estimate and its confidence interval (tensors of the values' leading
    shape, 0-d for one row).

    Attributes:
        estimate: the mean of the observed values.
        low, high: the interval's bounds.
        level: the nominal coverage, e.g. 0.95.
    """

    estimate: Tensor
    low: Tensor
    high: Tensor
    level: float

    def excludes(self, value: float = 0.0) -> Tensor:
        """Whether ``value`` lies outside [low, high] (boolean, leading shape)."""
        return (self.low > value) | (self.high < value)

    def covers(self, value: float | Tensor) -> Tensor:
        """Whether [low, high] contains ``value`` (boolean, leading shape)."""
        return (self.low <= value) & (value <= self.high)

    def __str__(self) -> str:
        return format_interval(self)


class Verdict(StrEnum):
    """The outcome of a paired comparison of method a against method b."""

    BETTER = "better"
    WORSE = "worse"
    UNDECIDED = "undecided"


@dataclass(frozen=True)
class Comparison:
    """Method a against method b on the same episodes.

    Attributes:
        a, b: the interval of each method's mean.
        difference: the paired interval of mean(a - b).
        verdict: "better" / "worse" where the difference's interval excludes zero (on
            the side given by ``lower_is_better``), else "undecided" (a 0-d comparison;
            for leading axes see :func:`verdicts`).
    """

    a: Interval
    b: Interval
    difference: Interval
    verdict: Verdict


@dataclass(frozen=True)
class SeedSpread:
    """One figure over training seeds.

    Attributes:
        mean: mean over seeds.
        std: sample standard deviation (ddof 1; 0 for one seed).
        low, high: smallest and largest value.
        seeds: number of seeds.
    """

    mean: float
    std: float
    low: float
    high: float
    seeds: int

    def __str__(self) -> str:
        return f"{self.mean:.3f} ± {self.std:.3f} (n={self.seeds})"


def _as_values(values: Tensor | Sequence[float]) -> Tensor:
    x = values if isinstance(values, Tensor) else torch.tensor(values, dtype=torch.float64)
    if not x.is_floating_point():
        x = x.double()
    if x.ndim < 1 or x.shape[-1] < 1:
        raise ShapeError(f"values must be (..., E) with E >= 1, got {tuple(x.shape)}")
    return x


def bootstrap_indices(episodes: int, resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                      device: torch.device | str | None = None) -> Tensor:
    """Resampled episode indices (R, E), drawn with replacement by a generator seeded
    with ``seed`` (the same seed gives the same indices)."""
    if episodes < 1 or resamples < 1:
        raise InvalidValueError(f"episodes and resamples must be >= 1, got {episodes}, {resamples}")
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, episodes, (resamples, episodes), generator=g).to(device)


def bootstrap_means(values: Tensor, index: Tensor) -> Tensor:
    """Means (..., R) of values (..., E) over each row of resampled indices (R, E)."""
    return values[..., index].mean(-1)


def percentile_interval(values: Tensor | Sequence[float], level: float = 0.95,
                        resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> Interval:
    """The percentile-bootstrap interval of the mean of per-episode values (..., E)
    (one interval per leading row, all rows resampled with the same indices)."""
    if not 0 < level < 1:
        raise InvalidValueError(f"level must be in (0, 1), got {level}")
    x = _as_values(values)
    index = bootstrap_indices(x.shape[-1], resamples, seed, x.device)
    means = bootstrap_means(x, index)
    alpha = (1 - level) / 2
    q = torch.tensor([alpha, 1 - alpha], dtype=means.dtype, device=means.device)
    low, high = torch.quantile(means, q, dim=-1)
    return Interval(estimate=x.mean(-1), low=low, high=high, level=level)


def paired_difference(a: Tensor | Sequence[float], b: Tensor | Sequence[float],
                      level: float = 0.95, resamples: int = DEFAULT_RESAMPLES,
                      seed: int = 0) -> Interval:
    """The paired-bootstrap interval of mean(a - b) for two methods' per-episode values
    (..., E) on the same episodes in the same order."""
    xa, xb = _as_values(a), _as_values(b)
    if xa.shape != xb.shape:
        raise ShapeError(f"paired values must have one shape (the same episodes), got "
                         f"{tuple(xa.shape)} and {tuple(xb.shape)}")
    return percentile_interval(xa - xb.to(xa), level, resamples, seed)


def wilson_interval(successes: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a proportion (Wilson 1927) from ``successes`` of ``n``
    (fractional counts allowed: seed-averaged indicators)."""
    if n <= 0:
        raise InvalidValueError(f"n must be > 0, got {n}")
    z = _normal_quantile(0.5 + level / 2)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(max(p * (1 - p) / n + z * z / (4 * n * n), 0.0))
    return max(0.0, centre - half), min(1.0, centre + half)


def _normal_quantile(q: float) -> float:
    return float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(q, dtype=torch.float64)))


def paired_proportion_difference(a: Tensor | Sequence[float], b: Tensor | Sequence[float],
                                 level: float = 0.95) -> Interval:
    """The interval of the difference of two paired proportions mean(a) - mean(b), a and
    b per-episode indicators (E,) in [0, 1] (seed averages allowed), by Newcombe's hybrid
    score method (Newcombe 1998, Stat. Med. 17:2635, method 10: the two Wilson intervals
    combined with the pairs' phi correlation).

    The percentile bootstrap of a 0/1 difference collapses to [0, 0] when the two agree
    on every episode (e.g. both collide in the same 3 of 50 episodes): zero discordant
    episodes in a sample do not make a discordance of rate 0.05 implausible. This
    interval keeps a width of about 3 / E in that case."""
    xa, xb = _as_values(a).double().flatten(), _as_values(b).double().flatten()
    if xa.shape != xb.shape:
        raise ShapeError(f"paired values must have one shape (the same episodes), got "
                         f"{tuple(xa.shape)} and {tuple(xb.shape)}")
    if bool(((xa < 0) | (xa > 1) | (xb < 0) | (xb > 1)).any()):
        raise InvalidValueError("paired proportions take per-episode values in [0, 1]")
    n = float(xa.numel())
    both, only_a = float((xa * xb).sum()), float((xa * (1 - xb)).sum())
    only_b, neither = float(((1 - xa) * xb).sum()), float(((1 - xa) * (1 - xb)).sum())
    p1, p2 = (both + only_a) / n, (both + only_b) / n
    l1, u1 = wilson_interval(both + only_a, n, level)
    l2, u2 = wilson_interval(both + only_b, n, level)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(margins) if margins > 0 else 0.0
    delta = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2,
                          0.0))
    eps = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2,
                        0.0))
    d = p1 - p2
    t = torch.tensor
    return Interval(estimate=t(d, dtype=torch.float64), low=t(max(-1.0, d - delta),
                                                              dtype=torch.float64),
                    high=t(min(1.0, d + eps), dtype=torch.float64), level=level)


def verdicts(difference: Interval, lower_is_better: bool = True) -> list[Verdict]:
    """The verdict of each row of a paired difference's interval (flattened)."""
    lo, hi = difference.low.flatten().tolist(), difference.high.flatten().tolist()
    out = []
    for low, high in zip(lo, hi, strict=True):
        if high < 0:
            out.append(Verdict.BETTER if lower_is_better else Verdict.WORSE)
        elif low > 0:
            out.append(Verdict.WORSE if lower_is_better else Verdict.BETTER)
        else:
            out.append(Verdict.UNDECIDED)
    return out


def compare(a: Tensor | Sequence[float], b: Tensor | Sequence[float],
            lower_is_better: bool = True, level: float = 0.95,
            resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> Comparison:
    """Method a against method b from their per-episode values (E,) on the same
    episodes: both intervals, the paired difference a - b and the verdict ("better"
    means a is better: lower where ``lower_is_better``, e.g. ADE)."""
    xa, xb = _as_values(a), _as_values(b)
    if xa.ndim != 1:
        raise ShapeError(f"compare takes per-episode values (E,), got {tuple(xa.shape)}; "
                         f"use paired_difference and verdicts for leading axes")
    diff = paired_difference(xa, xb, level, resamples, seed)
    return Comparison(
        a=percentile_interval(xa, level, resamples, seed),
        b=percentile_interval(xb, level, resamples, seed),
        difference=diff,
        verdict=verdicts(diff, lower_is_better)[0],
    )


def seed_spread(values: Tensor | Sequence[float]) -> SeedSpread:
    """Mean, sample standard deviation and range of one figure over seeds (S,)."""
    x = _as_values(values).double().flatten()
    std = float(x.std()) if x.numel() > 1 else 0.0
    return SeedSpread(mean=float(x.mean()), std=std, low=float(x.min()),
                      high=float(x.max()), seeds=int(x.numel()))


def format_interval(interval: Interval, digits: int = 3) -> str:
    """"0.452 [0.431, 0.470]" for a 0-d interval (one row)."""
    if interval.estimate.numel() != 1:
        raise ShapeError(f"format_interval formats one interval, got shape "
                         f"{tuple(interval.estimate.shape)}")
    e, lo, hi = (float(t) for t in (interval.estimate, interval.low, interval.high))
    if not all(math.isfinite(v) for v in (e, lo, hi)):
        return "n/a"
    return f"{e:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


# ---- per-episode metrics --------------------------------------------------------------
def episode_ade(predicted: Tensor, target: Tensor, position: M.Position = (0, 1)) -> Tensor:
    """Joint ADE (E,) of each episode: the position error averaged over its steps and
    agents (the mean over episodes is :func:`madg.evaluate.metrics.ade`)."""
    if predicted.ndim != 4:
        raise ShapeError(f"predicted must be (E, T, N, n), got {tuple(predicted.shape)}")
    return M.position_errors(predicted, target, position).mean(dim=(1, 2))


def episode_fde(predicted: Tensor, target: Tensor, position: M.Position = (0, 1)) -> Tensor:
    """Joint FDE (E,) of each episode: the last step's position error averaged over its
    agents."""
    if predicted.ndim != 4:
        raise ShapeError(f"predicted must be (E, T, N, n), got {tuple(predicted.shape)}")
    return M.position_errors(predicted, target, position)[:, -1].mean(dim=1)
