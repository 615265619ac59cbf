"""The embedding probe's targets and its gain over the prefix probe: the targets'
geometry, R^2 from per-episode sums against the direct R^2, and a verdict that can be
met and missed."""

from __future__ import annotations

import math

import pytest
import torch

from madg.evaluate import metrics as M
from madg.evaluate.study import Results
from madg.evaluate.study.probes import probe_gain, probe_sums, probe_targets, r2_from_sums
from madg.evaluate.study.targets import probe_targets as probe_target_rows


def test_goal_targets_are_along_and_across_the_prefix_heading() -> None:
    # One agent moving along (cos 30deg, sin 30deg) from (1, 2); goal 3 m ahead, 1 m left.
    th = math.radians(30.0)
    e, n = torch.tensor([math.cos(th), math.sin(th)]), torch.tensor([-math.sin(th),
                                                                    math.cos(th)])
    start = torch.tensor([1.0, 2.0])
    steps = torch.arange(6, dtype=torch.float64)[:, None] * 0.1
    p = start + steps * e  # (6, 2)
    states = torch.cat([p, torch.zeros_like(p)], -1)[None, :, None]  # (1, 6, 1, 4)
    goal = (start + 3.0 * e + 1.0 * n)[None, None]
    t = probe_targets(states, {"goal": goal, "weights": torch.ones(1, 1, 3)}, k=5)
    assert t["goal_longitudinal"].item() == pytest.approx(3.0)
    assert t["goal_lateral"].item() == pytest.approx(1.0)
    assert torch.equal(t["goal"], goal.double()) and t["weights"].shape == (1, 1, 3)


def test_r2_from_per_episode_sums_is_the_direct_r2() -> None:
    g = torch.Generator().manual_seed(0)
    y = torch.randn(30, 3, 2, generator=g, dtype=torch.float64)
    yhat = y + 0.5 * torch.randn(30, 3, 2, generator=g, dtype=torch.float64)
    s = probe_sums(y, yhat)
    direct = M.r2_score(yhat.reshape(-1, 2), y.reshape(-1, 2)).mean()
    assert r2_from_sums(s["sse"], s["sy"], s["syy"], s["n"]).item() == pytest.approx(
        direct.item(), rel=1e-10)


def _results(y: torch.Tensor, emb_pred: torch.Tensor, prefix_pred: torch.Tensor) -> Results:
    res = Results()
    sums = probe_sums(y, emb_pred)
    sums["sse_prefix"] = probe_sums(y, prefix_pred)["sse"]
    for stat, v in sums.items():
        for d in range(v.shape[-1]):
            res.add_episodes("madg", f"probe:weights:{stat}:{d}", v[:, d])
    return res


@pytest.mark.parametrize(("emb_noise", "prefix_noise", "verdict"),
                         [(0.1, 1.0, "met"), (1.0, 0.1, "missed"), (0.5, 0.5, "undecided")])
def test_the_probe_gain_target_can_be_met_missed_or_undecided(emb_noise: float,
                                                              prefix_noise: float,
                                                              verdict: str) -> None:
    g = torch.Generator().manual_seed(1)
    y = torch.randn(60, 2, 3, generator=g, dtype=torch.float64)
    e1 = torch.randn(60, 2, 3, generator=g, dtype=torch.float64)
    e2 = torch.randn(60, 2, 3, generator=g, dtype=torch.float64)
    # "undecided": the same noise level but independent draws, a gain near 0.
    res = _results(y, y + emb_noise * e1, y + prefix_noise * e2)
    iv = probe_gain(res, "madg", "weights")
    assert iv is not None and iv.low <= iv.estimate <= iv.high
    rows = probe_target_rows(res)
    assert [r.verdict for r in rows] == [verdict]
    assert "(weights)" in rows[0].target
