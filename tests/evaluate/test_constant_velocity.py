"""Constant velocity is exact on straight lines at constant speed, and only there."""

from __future__ import annotations

import math

import pytest
import torch

from madg.evaluate.baselines import ConstantVelocity, constant_velocity
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.game.dynamics import Unicycle
from madg.testing import straight_line_data


@pytest.mark.parametrize("dynamics", ["double_integrator", "unicycle"])
@pytest.mark.parametrize("history", [1, 3])
def test_exact_on_straight_lines(dynamics: str, history: int):
    data = straight_line_data(dynamics=dynamics)
    k = 5
    pred = constant_velocity(data.states[:, : k + 1], data.horizon - k, data.dt, dynamics,
                             history=history)
    true = data.states[:, k + 1 :]
    # The whole state, not only the position, continues the line.
    if dynamics == "unicycle":
        d = torch.remainder(pred[..., 3] - true[..., 3] + math.pi, 2 * math.pi) - math.pi
        torch.testing.assert_close(d, torch.zeros_like(d), atol=1e-10, rtol=0)
        pred, true = pred[..., :3], true[..., :3]
    torch.testing.assert_close(pred, true, atol=1e-10, rtol=0)


def test_protocol_gives_zero_error_on_straight_lines():
    data = straight_line_data()
    ev = evaluate_predictor(ConstantVelocity(), data, EvaluationSettings(observed=4),
                            method="cv")
    assert ev.ade == pytest.approx(0.0, abs=1e-10)
    assert ev.fde == pytest.approx(0.0, abs=1e-10)
    assert ev.goal_reach_rate == 1.0 and ev.data_goal_reach_rate == 1.0
    assert ev.min_distance_w1 == pytest.approx(0.0, abs=1e-10)


def test_not_exact_on_a_turning_unicycle():
    # Negative control: a unicycle turning at a constant rate leaves the line.
    f = Unicycle(0.1)
    x = torch.tensor([[[0.0, 0.0, 1.0, 0.0]]], dtype=torch.float64)
    u = torch.tensor([[0.0, 0.5]], dtype=torch.float64)
    traj = [x[:, 0]]
    for _ in range(30):
        traj.append(f(traj[-1], u))
    states = torch.stack(traj, dim=1).unsqueeze(2)  # (1, 31, 1, 4)
    pred = constant_velocity(states[:, :11], 20, 0.1, "unicycle")
    err = (pred[..., :2] - states[:, 11:, :, :2]).norm(dim=-1)
    assert float(err[:, -1].max()) > 0.5
    # and the error grows with the horizon
    assert bool((err[0, 1:, 0] > err[0, :-1, 0]).all())


def test_needs_two_observed_states():
    with pytest.raises(ValueError):
        constant_velocity(torch.zeros(1, 1, 2, 4), 3, 0.1)
