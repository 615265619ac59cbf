"""Least-squares extrapolation: constant acceleration is exact on parabolas, constant
velocity on lines (and not on parabolas), the window is chosen on validation."""

from __future__ import annotations

import math

import pytest
import torch

from madg.data.dataset import Dataset
from madg.evaluate.baselines.least_squares import (
    LeastSquaresExtrapolation,
    default_windows,
    polynomial_extrapolation,
    select_window,
)
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.game.dynamics import DoubleIntegrator
from madg.testing import straight_line_data

F64 = torch.float64


def parabola_data(episodes: int = 8, horizon: int = 30, noise: float = 0.0,
                  seed: int = 0) -> Dataset:
    """Double integrators under a constant random acceleration (forward Euler), so the
    positions lie exactly on parabolas in the step index; optional position noise."""
    g = torch.Generator().manual_seed(seed)
    f = DoubleIntegrator(0.1)
    x = torch.cat([4 * torch.rand(episodes, 2, 2, generator=g, dtype=F64) - 2,
                   torch.randn(episodes, 2, 2, generator=g, dtype=F64)], dim=-1)
    a = torch.randn(episodes, 2, 2, generator=g, dtype=F64)
    xs = [x]
    for _ in range(horizon):
        xs.append(f(xs[-1], a))
    states = torch.stack(xs, 1)
    states[..., :2] += noise * torch.randn(states[..., :2].shape, generator=g, dtype=F64)
    split = torch.tensor([0] * (episodes - 4) + [1, 1, 2, 2])
    return Dataset(states=states, controls=a.unsqueeze(1).expand(-1, horizon, -1, -1).clone(),
                   params={}, split=split, dt=0.1, dynamics="double_integrator",
                   scenario="parabola")


@pytest.mark.parametrize("window", [3, 5, 11])
@pytest.mark.parametrize("anchored", [False, True])
def test_constant_acceleration_is_exact_on_parabolas(window: int, anchored: bool):
    data = parabola_data()
    k = 10
    pred = polynomial_extrapolation(data.states[:, : k + 1], data.horizon - k, data.dt,
                                    degree=2, window=window, dynamics="double_integrator",
                                    anchored=anchored)
    # The whole state: forward-Euler velocities follow from the predicted positions.
    torch.testing.assert_close(pred, data.states[:, k + 1 :], atol=1e-9, rtol=0)


def test_constant_velocity_is_not_exact_on_parabolas():
    data = parabola_data()
    ev = evaluate_predictor(LeastSquaresExtrapolation(degree=1, window=5), data,
                            EvaluationSettings(observed=10))
    assert ev.ade > 0.1


@pytest.mark.parametrize("dynamics", ["double_integrator", "unicycle"])
@pytest.mark.parametrize("degree", [1, 2])
def test_exact_on_straight_lines(dynamics: str, degree: int):
    data = straight_line_data(dynamics=dynamics)
    k = 6
    pred = polynomial_extrapolation(data.states[:, : k + 1], data.horizon - k, data.dt,
                                    degree=degree, window=k + 1, dynamics=dynamics)
    true = data.states[:, k + 1 :]
    if dynamics == "unicycle":
        d = torch.remainder(pred[..., 3] - true[..., 3] + math.pi, 2 * math.pi) - math.pi
        torch.testing.assert_close(d, torch.zeros_like(d), atol=1e-9, rtol=0)
        pred, true = pred[..., :3], true[..., :3]
    torch.testing.assert_close(pred, true, atol=1e-9, rtol=0)


def test_two_point_constant_velocity_is_the_finite_difference():
    data = parabola_data()
    obs = data.states[:, :8]
    pred = polynomial_extrapolation(obs, 5, 0.1, degree=1, window=2)
    v = obs[:, -1, :, :2] - obs[:, -2, :, :2]
    s = torch.arange(1, 6, dtype=F64)[None, :, None, None]
    torch.testing.assert_close(pred[..., :2], obs[:, -1:, :, :2] + s * v.unsqueeze(1))
    # Other entries of unknown dynamics are held.
    torch.testing.assert_close(pred[..., 2:], obs[:, -1:, :, 2:].expand(-1, 5, -1, -1))


def test_window_and_degree_are_clipped_to_the_observed_steps():
    data = parabola_data()
    obs = data.states[:, :2]  # k = 1: two points, a line
    ca = polynomial_extrapolation(obs, 4, 0.1, degree=2, window=9)
    cv = polynomial_extrapolation(obs, 4, 0.1, degree=1, window=2)
    torch.testing.assert_close(ca, cv)


def test_batch_of_episodes_equals_episodes_one_by_one():
    data = parabola_data(noise=0.05)
    obs = data.states[:, :11]
    batch = polynomial_extrapolation(obs, 7, 0.1, degree=2, window=6, anchored=True)
    one = torch.cat([polynomial_extrapolation(obs[i : i + 1], 7, 0.1, degree=2, window=6,
                                              anchored=True) for i in range(obs.shape[0])])
    torch.testing.assert_close(batch, one)


def test_window_is_chosen_on_validation():
    # Noisy positions: longer windows average the noise out, so the validation split
    # prefers a long window for constant velocity on straight lines.
    clean = straight_line_data(episodes=12, horizon=30, split=[0] * 6 + [1] * 3 + [2] * 3)
    g = torch.Generator().manual_seed(0)
    states = clean.states.clone()
    states[..., :2] += 0.02 * torch.randn(states[..., :2].shape, generator=g, dtype=F64)
    data = Dataset(states=states, controls=None, params={}, split=clean.split, dt=clean.dt,
                   dynamics=clean.dynamics, scenario="noisy-lines")
    sel = select_window(data, degree=1, observed=10)
    assert [c.window for c in sel.candidates][::2] == list(default_windows(1, 10))
    assert sel.split == "val" and len(sel.val_ade) == len(sel.candidates)
    assert sel.predictor.window >= 8
    assert min(sel.val_ade) == sel.val_ade[sel.candidates.index(sel.predictor)]
    # The chosen window is the arg-min of an independent evaluation on the val split.
    ev = EvaluationSettings(observed=10, split="val")
    best = min(sel.candidates, key=lambda c: evaluate_predictor(c, data, ev).ade)
    assert best == sel.predictor
    # On exact parabolas constant acceleration has zero validation error for every window.
    sel2 = select_window(parabola_data(), degree=2, observed=10)
    assert max(sel2.val_ade) < 1e-9


def test_rejects_a_window_too_short_for_the_degree():
    with pytest.raises(ValueError):
        LeastSquaresExtrapolation(degree=2, window=2)
