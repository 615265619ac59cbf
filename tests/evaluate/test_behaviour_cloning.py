"""Behaviour cloning: exact inverse controls, learns a known feedback policy, seeded."""

from __future__ import annotations

import pytest
import torch

from madg.data.dataset import Dataset
from madg.errors import DataError
from madg.evaluate.baselines import (
    BCSettings,
    ConstantVelocity,
    inverse_controls,
    train_behaviour_cloning,
)
from madg.evaluate.baselines.behaviour_cloning import history_windows
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.game.dynamics import DoubleIntegrator, Unicycle

F64 = torch.float64


def policy(x: torch.Tensor) -> torch.Tensor:
    """A known joint feedback policy (E, N=2, 4) -> (E, 2, 2): each agent is pulled to
    the origin, damped, and pulled towards the other agent."""
    p, v = x[..., :2], x[..., 2:]
    other = p.flip(-2)
    return -1.0 * p - 1.5 * v + 0.5 * (other - p)


def feedback_data(episodes: int = 40, horizon: int = 30, with_controls: bool = True) -> Dataset:
    g = torch.Generator().manual_seed(3)
    f = DoubleIntegrator(0.1)
    x = torch.cat([4 * torch.rand(episodes, 2, 2, generator=g, dtype=F64) - 2,
                   torch.randn(episodes, 2, 2, generator=g, dtype=F64)], dim=-1)
    xs, us = [x], []
    for _ in range(horizon):
        u = policy(xs[-1])
        us.append(u)
        xs.append(f(xs[-1], u))
    split = torch.tensor([0] * (episodes - 10) + [1] * 5 + [2] * 5)
    return Dataset(
        states=torch.stack(xs, 1),
        controls=torch.stack(us, 1) if with_controls else None,
        params={},
        split=split,
        dt=0.1,
        dynamics="double_integrator",
        scenario="feedback",
    )


@pytest.mark.parametrize("dynamics", ["double_integrator", "unicycle"])
def test_inverse_controls_are_exact(dynamics: str):
    g = torch.Generator().manual_seed(0)
    f = DoubleIntegrator(0.1) if dynamics == "double_integrator" else Unicycle(0.1)
    u = torch.randn(3, 7, 2, 2, generator=g, dtype=F64)
    xs = [torch.randn(3, 2, 4, generator=g, dtype=F64)]
    for t in range(7):
        xs.append(f(xs[-1], u[:, t]))
    torch.testing.assert_close(inverse_controls(torch.stack(xs, 1), dynamics, 0.1), u)
    with pytest.raises(DataError):
        inverse_controls(torch.stack(xs, 1), "unknown", 0.1)


def test_history_windows_pad_with_the_first_state():
    s = torch.arange(4, dtype=F64).reshape(1, 4, 1, 1)  # states 0, 1, 2, 3
    w = history_windows(s, 3)  # (1, 4, 3, 1, 1), most recent first
    assert w[0, :, :, 0, 0].tolist() == [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 2, 1]]


@pytest.mark.parametrize("with_controls", [True, False])
def test_learns_a_known_feedback_policy(with_controls: bool):
    data = feedback_data(with_controls=with_controls)
    bc = train_behaviour_cloning(data, BCSettings(history=2, steps=600, seed=0))
    assert float(bc.losses[-20:].mean()) < 0.02 * float(bc.losses[:5].mean())
    test = data.split_subset("test")
    u = bc.controls(history_windows(test.states, 2)[:, 5])
    torch.testing.assert_close(u, policy(test.states[:, 5]), atol=0.1, rtol=0)
    settings = EvaluationSettings(observed=5)
    ev_bc = evaluate_predictor(bc, data, settings, method="bc")
    ev_cv = evaluate_predictor(ConstantVelocity(), data, settings, method="cv")
    assert ev_bc.ade < 0.2 * ev_cv.ade  # the policy curves back; the line does not


def test_same_seed_same_policy_other_seed_other_policy():
    data = feedback_data(episodes=20)
    s = BCSettings(steps=50, seed=7)
    a, b = train_behaviour_cloning(data, s), train_behaviour_cloning(data, s)
    torch.testing.assert_close(a.losses, b.losses, rtol=0, atol=0)
    for pa, pb in zip(a.network.parameters(), b.network.parameters(), strict=True):
        assert torch.equal(pa, pb)
    c = train_behaviour_cloning(data, BCSettings(steps=50, seed=8))
    assert not torch.equal(a.losses, c.losses)


def test_unknown_dynamics_and_empty_train_split_are_errors():
    data = feedback_data(episodes=12)
    from dataclasses import replace

    with pytest.raises(DataError, match="not known"):
        train_behaviour_cloning(replace(data, dynamics="unknown"))
    with pytest.raises(DataError, match="empty"):
        train_behaviour_cloning(replace(data, split=torch.full((12,), 2)))
