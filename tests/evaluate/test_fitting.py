"""Every baseline of fit_baseline fits by name on a tiny data set, predicts the right
shape and writes JSON-serialisable settings; an unknown name lists the valid ones."""

from __future__ import annotations

import json

import pytest
from test_behaviour_cloning import feedback_data

from madg.errors import MadgError
from madg.evaluate import sampling
from madg.evaluate.baselines.fitting import PREDICTION_BASELINES, fit_baseline
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor


@pytest.mark.parametrize("name", list(PREDICTION_BASELINES))
def test_fits_by_name(name: str):
    data = feedback_data(episodes=20, horizon=12)
    fitted = fit_baseline(name, data, observed=4, seed=0, quick=True)
    json.dumps(fitted.settings)
    ev = evaluate_predictor(fitted.predictor, data, EvaluationSettings(observed=4), name)
    assert ev.predicted.shape == (5, 8, 2, 4)
    if fitted.samples:
        se = sampling.evaluate_samples(fitted.predictor, data, fitted.samples,
                                       EvaluationSettings(observed=4))
        assert se.min_ade <= ev.ade + 1e-12


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(MadgError, match="cv_least_squares, ca_least_squares"):
        fit_baseline("kalman", feedback_data(episodes=20, horizon=12), observed=4)
