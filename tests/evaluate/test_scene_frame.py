"""The learned baselines' frame: data in a map frame far from (0, 0) is learned as well
as the same scenes at (0, 0) (madg.evaluate.baselines.scene_encoder, Scales)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from test_behaviour_cloning import feedback_data

from madg.data.dataset import Dataset
from madg.evaluate.baselines.forecaster import ForecasterSettings, train_forecaster
from madg.evaluate.baselines.recurrent_bc import RecurrentBCSettings, train_recurrent_bc
from madg.evaluate.baselines.scene_encoder import Scales, rotate_states
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

F64 = torch.float64
SHIFT = torch.tensor([250.0, -120.0], dtype=F64)


def moved(data: Dataset, shift: torch.Tensor = SHIFT, scenario: str | None = None) -> Dataset:
    """The same episodes with every position moved by ``shift`` (velocities unchanged)."""
    states = data.states.clone()
    states[..., :2] += shift
    return replace(data, states=states, scenario=scenario or data.scenario)


def test_the_origin_is_the_training_centroid_unless_the_scenario_is_built_in():
    data = moved(feedback_data(episodes=20, horizon=8))
    centroid = data.states[..., :2].reshape(-1, 2).mean(0)
    s = Scales.fit(data)
    assert s.origin == pytest.approx(tuple(centroid.tolist()), rel=1e-12)
    rms = float((data.states[..., :2] - centroid).pow(2).sum(-1).mean().sqrt())
    assert s.position == pytest.approx(rms, rel=1e-12)
    # A built-in scenario's scenes are centred at (0, 0) by construction: kept there.
    built_in = Scales.fit(replace(data, scenario="crossing"))
    assert built_in.origin == (0.0, 0.0)
    assert built_in.position > 100.0  # the RMS distance from (0, 0), ~277 m


def test_rotation_about_the_origin_keeps_the_origin_and_the_distances():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(5, 3, 2, 4, generator=g, dtype=F64)
    angle = 2 * math.pi * torch.rand(5, generator=g, dtype=F64)
    o = (250.0, -120.0)
    about = rotate_states(x + torch.tensor([*o, 0.0, 0.0], dtype=F64), angle,
                          "double_integrator", o)
    at_zero = rotate_states(x, angle, "double_integrator")
    torch.testing.assert_close(about[..., :2] - torch.tensor(o, dtype=F64), at_zero[..., :2])
    torch.testing.assert_close(about[..., 2:], at_zero[..., 2:])  # velocities rotate alike


TRAINERS = {
    "forecaster": lambda data: train_forecaster(data, ForecasterSettings(
        observed=4, epochs=3, patience=3, batch_size=4, hidden=16, pool=8, seed=3)),
    "recurrent_bc": lambda data: train_recurrent_bc(data, RecurrentBCSettings(
        observed=4, epochs=3, patience=3, batch_size=4, hidden=16, pool=8, seed=3)),
}


@pytest.mark.parametrize("method", sorted(TRAINERS))
def test_a_map_frame_predicts_as_the_same_scenes_at_zero(method: str):
    """Train on the scenes, and on the same scenes 277 m away (a data set of no built-in
    scenario: its frame is its centroid's): the predictions are the moved ones. Negative
    control: the moved scenes named as a built-in scenario keep the origin at (0, 0)
    (the frame before this change), and the predictions are not."""
    data = feedback_data(episodes=20, horizon=16)
    ev = EvaluationSettings(observed=4)
    base = evaluate_predictor(TRAINERS[method](data), data, ev)
    far = moved(data)
    ev_far = evaluate_predictor(TRAINERS[method](far), far, ev)
    shift = SHIFT.to(ev_far.predicted)
    # float32 networks: positions near 277 m carry ~3e-5 m of rounding.
    torch.testing.assert_close(ev_far.predicted[..., :2] - shift, base.predicted[..., :2],
                               atol=5e-3, rtol=0.0)
    assert ev_far.ade == pytest.approx(base.ade, abs=5e-3)
    old = moved(data, scenario="crossing")
    ev_old = evaluate_predictor(TRAINERS[method](old), old, ev)
    gap = (ev_old.predicted[..., :2] - shift - base.predicted[..., :2]).abs().max()
    assert float(gap) > 0.05, float(gap)
