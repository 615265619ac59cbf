"""The observe-k-then-predict protocol: what predictors see, what is scored, bad input."""

from __future__ import annotations

import json

import pytest
import torch

from madg.errors import DataError, InvalidValueError, NonFiniteError, ShapeError
from madg.evaluate.baselines import ConstantVelocity
from madg.evaluate.protocol import (
    EvaluationSettings,
    PredictionInfo,
    evaluate_predictions,
    evaluate_predictor,
    observe,
    one_step_errors,
    predict,
)
from madg.testing import straight_line_data


class Recorder:
    """Returns the truth shifted by ``offset`` metres; records what it was shown."""

    def __init__(self, data, offset=(0.0, 0.0)):
        self.data, self.offset, self.calls = data, torch.tensor(offset, dtype=torch.float64), []

    def __call__(self, observed: torch.Tensor, info: PredictionInfo) -> torch.Tensor:
        self.calls.append((observed.clone(), info))
        k = info.observed
        out = self.data.states[info.episodes, k + 1 : k + 1 + info.steps].clone()
        out[..., :2] += self.offset
        return out


def test_predictor_sees_steps_0_to_k_and_predicts_the_rest():
    data = straight_line_data(episodes=7, horizon=12, split=[0, 2, 0, 2, 1, 2, 0])
    rec = Recorder(data)
    ev = evaluate_predictor(rec, data, EvaluationSettings(observed=4), method="truth")
    (obs, info), = rec.calls
    assert info.episodes.tolist() == [1, 3, 5]  # the test split, as indices into data
    assert obs.shape == (3, 5, 2, 4) and torch.equal(obs, data.states[[1, 3, 5], :5])
    assert info.steps == 8 and info.observed == 4 and info.dt == data.dt
    assert info.controls is not None and info.controls.shape == (3, 4, 2, 2)
    assert ev.predicted.shape == (3, 8, 2, 4) and torch.equal(ev.target, data.states[[1, 3, 5], 5:])
    assert ev.ade == 0.0 and ev.fde == 0.0
    assert ev.collision_rate == ev.data_collision_rate
    assert ev.num_episodes == 3


def test_an_offset_prediction_scores_its_offset():
    data = straight_line_data(episodes=6, horizon=10)
    ev = evaluate_predictor(Recorder(data, offset=(3.0, 4.0)), data,
                            EvaluationSettings(observed=3))
    assert ev.ade == pytest.approx(5.0) and ev.fde == pytest.approx(5.0)
    assert ev.ade_per_agent == pytest.approx((5.0, 5.0))
    assert ev.error_by_horizon == pytest.approx((5.0,) * 7)
    # Moving every agent alike keeps their distances: same collisions and distribution.
    assert ev.collision_rate == ev.data_collision_rate
    assert ev.min_distance_w1 == pytest.approx(0.0, abs=1e-12)
    # The goals (final data positions) are now 5 m away.
    assert ev.goal_reach_rate == 0.0 and ev.data_goal_reach_rate == 1.0
    json.dumps(ev.metrics())


def test_batches_give_the_same_predictions():
    data = straight_line_data(episodes=9, horizon=10, split=[2] * 9)
    cv = ConstantVelocity(history=2)
    whole = predict(cv, data, 3)
    rec = Recorder(data)
    parts = predict(cv, data, 3, batch_size=4)
    torch.testing.assert_close(whole, parts)
    predict(rec, data, 3, batch_size=4)
    assert [c[1].episodes.tolist() for c in rec.calls] == [[0, 1, 2, 3], [4, 5, 6, 7], [8]]


def test_scoring_predictions_made_elsewhere():
    # e.g. the online adaptation's whole trajectories (E, T+1, N, n): score steps k+1..T.
    data = straight_line_data(episodes=6, horizon=10)
    test = data.split_subset("test")
    full = test.states.clone()
    full[:, 4:, :, 0] += 1.0
    ev = evaluate_predictions(full[:, 4:], test, observed=3, method="elsewhere")
    assert ev.ade == pytest.approx(1.0) and ev.method == "elsewhere"
    with pytest.raises(ShapeError):
        evaluate_predictions(full, test, observed=3)


def test_collision_radius_comes_from_settings_or_data():
    data = straight_line_data(episodes=6, horizon=10)
    big = evaluate_predictor(Recorder(data), data, EvaluationSettings(observed=3, radius=50.0))
    assert big.collision_rate == 1.0 and big.data_collision_rate == 1.0
    none = evaluate_predictor(Recorder(data), data, EvaluationSettings(observed=3, radius=0.0))
    assert none.collision_rate == 0.0


def test_one_step_errors():
    data = straight_line_data(episodes=6, horizon=10)
    errs = one_step_errors(ConstantVelocity(), data)
    assert errs.shape == (9,) and float(errs.abs().max()) < 1e-10
    shifted = one_step_errors(Recorder(data, offset=(0.0, 2.0)), data)
    torch.testing.assert_close(shifted, torch.full((9,), 2.0, dtype=torch.float64))


def test_empty_test_split_is_a_clear_error():
    data = straight_line_data(episodes=4, split=[0, 0, 1, 1])
    with pytest.raises(DataError, match="test split .* is empty"):
        evaluate_predictor(ConstantVelocity(), data)


@pytest.mark.parametrize("k", [0, 20, 25])
def test_k_outside_the_episode_is_a_clear_error(k: int):
    data = straight_line_data(horizon=20)
    with pytest.raises(DataError, match=f"k={k} must be in 1..19"):
        evaluate_predictor(ConstantVelocity(), data, EvaluationSettings(observed=k))
    with pytest.raises(DataError):
        observe(data, k)


def test_bad_predictions_are_clear_errors():
    data = straight_line_data()
    short = lambda obs, info: torch.zeros(obs.shape[0], info.steps - 1, 2, 4)  # noqa: E731
    with pytest.raises(ShapeError, match="short returned"):
        evaluate_predictor(short, data, EvaluationSettings(observed=5), method="short")
    nan = lambda obs, info: torch.full((obs.shape[0], info.steps, 2, 4), float("nan"))  # noqa: E731
    with pytest.raises(NonFiniteError):
        evaluate_predictor(nan, data, EvaluationSettings(observed=5))


def test_settings_are_validated():
    with pytest.raises(ValueError):
        EvaluationSettings(split="holdout")
    with pytest.raises(ValueError):
        EvaluationSettings(goal_threshold=0.0)


def test_one_step_velocity_errors_of_constant_velocity():
    """Straight lines at constant speed: constant velocity's next velocity is exact."""
    data = straight_line_data()
    errs = one_step_errors(ConstantVelocity(), data, "test", quantity="velocity")
    assert float(errs.abs().max()) < 1e-9
    with pytest.raises(InvalidValueError):
        one_step_errors(ConstantVelocity(), data, "test", quantity="speed")
