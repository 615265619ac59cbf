"""The study's statistics: per-episode values of each evaluation, 95 % paired-bootstrap
intervals over the test episodes (each episode's value averaged over the seeds first),
the seed spread, paired comparisons with a verdict, and the targets that can fail.

A target's verdict is "met" where the whole interval lies on the target's side,
"missed" where the whole interval lies on the other side, else "undecided"."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.evaluate import metrics as M
from madg.evaluate import statistics as S
from madg.evaluate.study.results import Results

#: Half-width (in collision rate) of the band around the data's collision rate that the
#: two-sided collision target accepts.
COLLISION_BAND = 0.05


def episode_metrics(ev: Any, data: Dataset, split: str = "test",
                    radius: float | None = None) -> dict[str, list[float]]:
    """Per-episode values of an Evaluation on the ``split`` of ``data``: ADE, FDE,
    collision (0/1, the prediction's minus the data's as ``collision_excess``; agent
    radius ``radius``, None: the data's) and the fraction of agents reaching their
    goals."""
    from madg.evaluate.protocol import EvaluationSettings, collision_radius, select_split

    test = data.subset(select_split(data, split))
    if test.num_episodes != ev.num_episodes:  # evaluated on another split: no intervals
        return {}
    pred, target = ev.predicted.to(torch.float64), ev.target.to(torch.float64)
    out = {"ade": S.episode_ade(pred, target), "fde": S.episode_fde(pred, target)}
    if test.num_agents >= 2:
        r = collision_radius(test, radius)
        c, cd = M.collisions(pred, r).double(), M.collisions(target, r).double()
        out["collision"] = c
        out["collision_excess"] = c - cd
    if "goal" in test.params:
        thr = EvaluationSettings().goal_threshold
        out["goal_reach"] = M.goal_reached(pred, test.params["goal"], thr).double().mean(1)
        out["data_goal_reach"] = M.goal_reached(target, test.params["goal"],
                                                thr).double().mean(1)
    return {k: [float(x) for x in v] for k, v in out.items()}


def episode_values(res: Results, method: str, metric: str) -> Tensor | None:
    """(E,) per-episode values of ``method``, averaged over its seeds."""
    per_seed = res.episodes.get(method, {}).get(metric)
    if not per_seed or len({len(v) for v in per_seed}) != 1 or not per_seed[0]:
        return None
    return torch.tensor(per_seed, dtype=torch.float64).mean(0)


#: Per-episode proportions (a 0/1 collision, the fraction of an episode's agents reaching
#: their goals; seed-averaged): their rate's interval is Wilson's score interval with the
#: episode as the trial, which keeps a width where the bootstrap of a sample without (or
#: with only) events collapses to a point, and is conservative for a fraction of
#: several agents (its variance is at most p (1 - p)).
PROPORTIONS = ("collision", "goal_reach", "data_goal_reach")


def values_interval(x: Tensor, metric: str) -> S.Interval:
    """The 95 % interval of the mean of per-episode values ``x`` (E,) of ``metric``:
    Wilson's for a proportion (:data:`PROPORTIONS`), else the percentile bootstrap."""
    if metric in PROPORTIONS:
        low, high = S.wilson_interval(float(x.sum()), float(x.numel()))
        return S.Interval(estimate=x.mean(), low=torch.tensor(low, dtype=x.dtype),
                          high=torch.tensor(high, dtype=x.dtype), level=0.95)
    return S.percentile_interval(x)


def interval(res: Results, method: str, metric: str) -> S.Interval | None:
    x = episode_values(res, method, metric)
    return None if x is None else values_interval(x, metric)


def fmt_interval(res: Results, method: str, metric: str) -> str:
    """"0.452 [0.431, 0.470]" (the seed-averaged mean and its 95 % interval), or the
    mean ± the seed spread where no per-episode values exist."""
    iv = interval(res, method, metric)
    if iv is not None:
        return S.format_interval(iv)
    s = res.summary(method, metric)
    if s is None:
        return "–"
    return f"{s[0]:.3f} ± {s[1]:.3f}" if s[2] > 1 else f"{s[0]:.3f}"


def fmt_spread(res: Results, method: str, metric: str) -> str:
    """"± 0.012 (n=3)": the standard deviation over seeds of the per-seed means over all
    the test episodes (of every data set, where several are pooled, so that a seed's
    mean spans the same episodes as the interval), else of the per-seed values."""
    per_seed = res.episodes.get(method, {}).get(metric)
    if per_seed and len({len(v) for v in per_seed}) == 1 and per_seed[0]:
        vals = [sum(v) / len(v) for v in per_seed]
    else:
        vals = res.values.get(method, {}).get(metric, [])
    if not vals:
        return "–"
    sp = S.seed_spread(vals)
    return f"± {sp.std:.3f} (n={sp.seeds})" if sp.seeds > 1 else "(1 seed)"


def ratio_interval(a: Tensor, b: Tensor, resamples: int = S.DEFAULT_RESAMPLES,
                   seed: int = 0) -> S.Interval:
    """Paired-bootstrap interval of mean(a) / mean(b) (same episodes)."""
    index = S.bootstrap_indices(a.shape[-1], resamples, seed)
    r = S.bootstrap_means(a, index) / S.bootstrap_means(b, index)
    q = torch.tensor([0.025, 0.975], dtype=r.dtype)
    low, high = torch.quantile(r, q)
    return S.Interval(estimate=a.mean() / b.mean(), low=low, high=high, level=0.95)


@dataclass(frozen=True)
class Target:
    """One row of the targets table."""

    target: str
    reference: str
    measured: str
    verdict: str  # "met", "missed", "undecided" or "n/a"

    def row(self) -> dict[str, str]:
        return {"target": self.target, "reference": self.reference, "measured": self.measured,
                "verdict": self.verdict}


def bound_verdict(iv: S.Interval, bound: float, upper: bool = True) -> str:
    """"met" if the interval lies below ``bound`` (above it for ``upper=False``),
    "missed" if it lies on the other side, else "undecided"."""
    lo, hi = float(iv.low), float(iv.high)
    if upper:
        return "met" if hi <= bound else "missed" if lo > bound else "undecided"
    return "met" if lo >= bound else "missed" if hi < bound else "undecided"


def band_verdict(iv: S.Interval, half: float) -> str:
    """Two-sided: "met" if the interval lies inside [-half, half], "missed" if wholly
    outside it, else "undecided"."""
    lo, hi = float(iv.low), float(iv.high)
    if -half <= lo and hi <= half:
        return "met"
    return "missed" if lo > half or hi < -half else "undecided"


#: Methods told every agent's goal (the goal-conditioned track): like the oracle, they are
#: not a baseline of the track where the goals are private.
GIVEN_GOALS = ("learned_game_goals",)


def strongest_baseline(res: Results, exclude: tuple[str, ...]) -> str | None:
    """The method of lowest seed-averaged test ADE that is not an oracle, not told the
    goals (:data:`GIVEN_GOALS`) and not a madg variant."""
    best, best_ade = None, float("inf")
    for method in res.episodes:
        if method in exclude or method in GIVEN_GOALS or method.startswith(
                ("madg", "ablation:")) or "oracle" in method:
            continue
        x = episode_values(res, method, "ade")
        if x is not None and float(x.mean()) < best_ade:
            best, best_ade = method, float(x.mean())
    return best


def comparisons(res: Results, method: str = "learned_game") -> list[dict[str, str]]:
    """``method`` against the inverse game (ceiling ratio), the strongest non-oracle
    baseline and madg's policy model (paired ADE difference and verdict)."""
    a = episode_values(res, method, "ade")
    if a is None:
        return []
    rows = []
    ceiling = episode_values(res, "inverse_game", "ade")
    if ceiling is not None:
        rows.append({"against": "inverse_game (ceiling)", "measure": "ADE ratio",
                     "value": S.format_interval(ratio_interval(a, ceiling)),
                     "verdict": "–"})
    others = [strongest_baseline(res, exclude=(method, "inverse_game", "mairl_goal")), "madg",
              "inverse_game"]
    for other in dict.fromkeys(o for o in others if o is not None):
        b = episode_values(res, other, "ade")
        if b is None or b.shape != a.shape:
            continue
        c = S.compare(a, b)
        rows.append({"against": other, "measure": "ADE difference (a - b)",
                     "value": S.format_interval(c.difference), "verdict": str(c.verdict)})
    return rows
