"""`madg evaluate`'s intervals: per-episode values, each metric's 95 % interval and the
first method against the others, on evaluations whose answer is known."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from madg.cli.evaluate_commands import interval_summary
from madg.testing import goal_seeking


def _ev(method: str, predicted: torch.Tensor, target: torch.Tensor) -> SimpleNamespace:
    return SimpleNamespace(method=method, predicted=predicted, target=target,
                           num_episodes=predicted.shape[0])


def test_intervals_cover_the_mean_and_the_verdict_follows_the_difference() -> None:
    data = goal_seeking(E=40, T=12, N=2, seed=0)
    target = data.states[:, 5:]
    g = torch.Generator().manual_seed(0)
    near = target + 0.01 * torch.randn(target.shape, generator=g, dtype=target.dtype)
    far = target + 0.5 * torch.randn(target.shape, generator=g, dtype=target.dtype)
    near2 = target + 0.01 * torch.randn(target.shape, generator=g, dtype=target.dtype)
    evs = [_ev("a", near, target), _ev("far", far, target), _ev("same", near2, target)]
    out = interval_summary(evs, data, "all")
    assert set(out["episodes"]) == {"a", "far", "same"}
    assert len(out["episodes"]["a"]["ade"]) == 40
    for method in ("a", "far", "same"):
        est, low, high = out["intervals"][method]["ade"]
        assert low < est < high
        mean = sum(out["episodes"][method]["ade"]) / 40
        assert abs(est - mean) < 1e-12
    verdicts = {r["against"]: r["verdict"] for r in out["comparisons"]}
    assert verdicts == {"far": "better", "same": "undecided"}


def test_a_constant_proportion_keeps_a_width() -> None:
    """No agent reaches its goal: the bootstrap would give the point [0, 0]; Wilson's
    interval keeps the uncertainty of 40 trials."""
    data = goal_seeking(E=40, T=12, N=2, seed=0)
    target = data.states[:, 5:]
    away = target.clone()
    away[..., :2] += 10.0
    out = interval_summary([_ev("away", away, target)], data, "all")
    est, low, high = out["intervals"]["away"]["goal_reach"]
    assert est == 0.0 and low == 0.0 and 0.05 < high < 0.15
    assert out["comparisons"] == []
