"""Metrics against hand-computed values on tiny inputs."""

from __future__ import annotations

import math

import pytest
import torch

from madg.errors import ShapeError
from madg.evaluate import metrics as M

F64 = torch.float64


def _states(positions: list) -> torch.Tensor:
    """(E, T, N, 4) states with the given (E, T, N, 2) positions and zero velocities."""
    p = torch.tensor(positions, dtype=F64)
    return torch.cat([p, torch.zeros_like(p)], dim=-1)


@pytest.fixture
def pair() -> tuple[torch.Tensor, torch.Tensor]:
    # One episode, two steps, two agents; the truth is at the origin.
    pred = _states([[[[3.0, 4.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 2.0]]]])
    return pred, torch.zeros_like(pred)


def test_displacement_errors_by_hand(pair):
    pred, true = pair
    torch.testing.assert_close(M.position_errors(pred, true),
                               torch.tensor([[[5.0, 1.0], [0.0, 2.0]]], dtype=F64))
    assert float(M.ade(pred, true)) == pytest.approx(2.0)  # (5 + 1 + 0 + 2) / 4
    assert M.ade_per_agent(pred, true).tolist() == pytest.approx([2.5, 1.5])
    assert float(M.fde(pred, true)) == pytest.approx(1.0)  # (0 + 2) / 2
    assert M.fde_per_agent(pred, true).tolist() == pytest.approx([0.0, 2.0])
    assert M.error_by_horizon(pred, true).tolist() == pytest.approx([3.0, 1.0])
    # Only positions count: velocities far off change nothing.
    off = pred.clone()
    off[..., 2:] = 7.0
    assert float(M.ade(off, true)) == pytest.approx(2.0)


def test_min_ade_joint_and_marginal(pair):
    pred, true = pair
    other = true.clone()
    other[:, :, 1, 0] = 10.0  # agent 0 exact, agent 1 10 m off at every step
    samples = torch.stack([pred, other], dim=1)  # (E, S=2, T, N, n)
    # Scene ADEs: sample 0 -> 2.0, sample 1 -> (0 + 10) / 2 = 5.0.
    assert float(M.min_ade(samples, true, joint=True)) == pytest.approx(2.0)
    # Per agent: agent 0 best is sample 1 (0), agent 1 best is sample 0 (1.5).
    assert float(M.min_ade(samples, true, joint=False)) == pytest.approx(0.75)


def test_shape_mismatch_is_an_error(pair):
    pred, true = pair
    with pytest.raises(ShapeError):
        M.ade(pred[:, :1], true)


def test_pairwise_and_min_distances():
    s = _states([[[[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]]]])  # E=1, T=1, N=3
    assert M.agent_pairs(3).tolist() == [[0, 1], [0, 2], [1, 2]]
    d = M.pairwise_distances(s)
    assert d.shape == (1, 1, 3)
    assert d[0, 0].tolist() == pytest.approx([5.0, 1.0, math.sqrt(18.0)])
    assert M.min_distances(s).tolist() == pytest.approx([1.0])
    with pytest.raises(ShapeError):
        M.pairwise_distances(s[:, :, :1])


def test_collisions_with_scalar_and_per_agent_radii():
    near = [[[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]]]  # agents 0 and 2 are 1 m apart
    far = [[[0.0, 0.0], [3.0, 4.0], [0.0, 3.0]]]
    s = _states([near, far])  # E=2, T=1
    assert M.collisions(s, 0.6).tolist() == [True, False]  # 1.0 < 1.2
    assert M.collisions(s, 0.4).tolist() == [False, False]  # 1.0 > 0.8
    assert float(M.collision_rate(s, 0.6)) == pytest.approx(0.5)
    per_agent = torch.tensor([0.1, 0.1, 0.95], dtype=F64)  # pair (0, 2): 1.05 > 1
    assert M.collisions(s, per_agent).tolist() == [True, False]
    per_episode = torch.tensor([[0.1, 0.1, 0.1], [0.1, 0.1, 3.0]], dtype=F64)
    assert M.collisions(s, per_episode).tolist() == [False, True]  # pair (0, 2): 3.1 > 3
    with pytest.raises(ShapeError):
        M.collisions(s, torch.ones(4, dtype=F64))


def test_goal_reach():
    s = _states([[[[0.0, 0.0], [5.0, 5.0]], [[1.0, 0.0], [5.0, 4.0]]]])  # final: (1,0), (5,4)
    goals = torch.tensor([[[1.2, 0.0], [5.0, 5.0]]], dtype=F64)
    assert M.goal_reached(s, goals, 0.5).tolist() == [[True, False]]  # 0.2 m and 1 m
    assert float(M.goal_reach_rate(s, goals, 0.5)) == pytest.approx(0.5)
    assert float(M.goal_reach_rate(s, goals, 1.5)) == pytest.approx(1.0)
    with pytest.raises(ShapeError):
        M.goal_reached(s, goals[..., :1], 0.5)


def test_wasserstein_by_hand_and_against_scipy():
    t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
    assert float(M.wasserstein_1(t([0.0, 1.0]), t([0.5]))) == pytest.approx(0.5)
    assert float(M.wasserstein_1(t([0.0, 1.0, 2.0]), t([1.0, 2.0, 3.0]))) == pytest.approx(1.0)
    # F_a = 2/3 and F_b = 1/2 on [0, 1): 1/6.
    assert float(M.wasserstein_1(t([0.0, 0.0, 1.0]), t([0.0, 1.0]))) == pytest.approx(1 / 6)
    assert float(M.wasserstein_1(t([0.3, 0.7]), t([0.7, 0.3]))) == 0.0
    stats = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(0)
    a = torch.randn(37, generator=g, dtype=F64)
    b = 0.5 + 2 * torch.rand(23, generator=g, dtype=F64)
    ref = stats.wasserstein_distance(a.numpy(), b.numpy())
    assert float(M.wasserstein_1(a, b)) == pytest.approx(ref, rel=1e-10)
    with pytest.raises(ShapeError):
        M.wasserstein_1(t([]), t([1.0]))


def test_histogram_pair():
    h = M.histogram_pair(torch.tensor([0.1, 0.2, 0.9]), torch.tensor([0.6]), bins=2,
                         limits=(0.0, 1.0))
    assert h.edges.tolist() == pytest.approx([0.0, 0.5, 1.0])
    assert h.predicted.tolist() == pytest.approx([2 / 3, 1 / 3])
    assert h.data.tolist() == pytest.approx([0.0, 1.0])
    auto = M.histogram_pair(torch.tensor([1.0, 3.0]), torch.tensor([2.0]), bins=4)
    assert auto.edges[0] == 1.0 and auto.edges[-1] == 3.0
    assert float(auto.predicted.sum()) == pytest.approx(1.0)


def test_linear_probe_exact_and_noisy():
    g = torch.Generator().manual_seed(1)
    W = torch.tensor([[1.0, -2.0], [0.5, 0.0], [0.0, 3.0]], dtype=F64)
    b = torch.tensor([0.3, -1.0], dtype=F64)
    x_fit = torch.randn(50, 3, generator=g, dtype=F64)
    x_test = torch.randn(40, 3, generator=g, dtype=F64)
    probe = M.linear_probe(x_fit, x_fit @ W + b, x_test, x_test @ W + b)
    torch.testing.assert_close(probe.weight, W)
    torch.testing.assert_close(probe.bias, b)
    assert probe.r2.tolist() == pytest.approx([1.0, 1.0])
    # Leading axes are flattened: embeddings (E, N, d) against parameters (E, N, k).
    p2 = M.linear_probe(x_fit.reshape(25, 2, 3), (x_fit @ W + b).reshape(25, 2, 2),
                        x_test.reshape(20, 2, 3), (x_test @ W + b).reshape(20, 2, 2))
    torch.testing.assert_close(p2.r2, probe.r2)

    # y = x w + noise with var(x w) = 5 and noise variance 1: R^2 = 5 / 6; a target
    # independent of x scores about 0 (a probe that cannot fail would score high here).
    n = 20000
    x_fit = torch.randn(n, 3, generator=g, dtype=F64)
    x_test = torch.randn(n, 3, generator=g, dtype=F64)
    w = torch.tensor([1.0, 2.0, 0.0], dtype=F64)

    def targets(x: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(x.shape[0], 2, generator=g, dtype=F64)
        return torch.stack([x @ w + noise[:, 0], noise[:, 1]], dim=-1)

    noisy = M.linear_probe(x_fit, targets(x_fit), x_test, targets(x_test))
    assert float(noisy.r2[0]) == pytest.approx(5 / 6, abs=0.01)
    assert abs(float(noisy.r2[1])) < 0.01
    assert float(noisy.mean_r2) == pytest.approx(float(noisy.r2.mean()))


def test_linear_probe_constant_target_and_rank_deficiency():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(30, 2, generator=g, dtype=F64)
    x = torch.cat([x, x[:, :1]], dim=-1)  # a duplicated column: X'X is singular
    y = torch.stack([x[:, 0] + x[:, 1], torch.full((30,), 4.0, dtype=F64)], dim=-1)
    probe = M.linear_probe(x[:20], y[:20], x[20:], y[20:])
    assert float(probe.r2[0]) == pytest.approx(1.0)
    assert math.isnan(float(probe.r2[1]))  # a constant target has no R^2
    assert float(probe.mean_r2) == pytest.approx(1.0)  # the mean skips it
    ridge = M.linear_probe(x[:20], y[:20], x[20:], y[20:], ridge=1e-8)
    assert float(ridge.r2[0]) == pytest.approx(1.0, abs=1e-6)


def test_cosine_similarity():
    a = torch.tensor([[1.0, 1.0, 8.0], [0.5, 0.5, 10.0]], dtype=F64)
    assert M.cosine_similarity(a, 3 * a).tolist() == pytest.approx([1.0, 1.0])
    assert float(M.cosine_similarity(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0]))) == 0.0
    # The prior work's reported recovery: about 0.9999 per agent.
    rec = torch.tensor([[0.93, 1.01, 7.59], [0.66, 0.52, 12.90]], dtype=F64)
    assert (M.cosine_similarity(rec, a) > 0.999).all()
