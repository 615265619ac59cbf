"""madg's model behind the evaluation protocol's Predictor interface: the same numbers
as adapting and scoring by hand, and no look at the steps it predicts."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.errors import MadgError
from madg.evaluate.protocol import (
    EvaluationSettings,
    evaluate_predictions,
    evaluate_predictor,
    observe,
)
from madg.learn.adapt import adapt
from madg.learn.predictor import MADGPredictor


def test_the_predictor_is_adapt_then_evaluate(trained_run) -> None:  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    k = 6
    held = data.split_subset("test")
    pred = MADGPredictor(res.model, loss=res.config.loss, steps=30, seed=1)
    ev = evaluate_predictor(pred, data, EvaluationSettings(observed=k), "madg")
    ev0 = evaluate_predictor(replace(pred, embeddings="initial"), data,
                             EvaluationSettings(observed=k))
    ad = adapt(res.model, held, observed=k, steps=30, loss=res.config.loss, seed=1)
    ref = evaluate_predictions(ad.predicted[:, k + 1 :].to(held.states), held, k)
    ref0 = evaluate_predictions(ad.predicted_initial[:, k + 1 :].to(held.states), held, k)
    assert torch.equal(ev.predicted, ref.predicted) and ev.ade == ref.ade
    assert torch.equal(ev0.predicted, ref0.predicted) and ev0.fde == ref0.fde
    assert ev.ade < ev0.ade  # the fit helps: "initial" is another prediction
    fitted = pred.fit(*observe(held, k)).embeddings
    torch.testing.assert_close(fitted, ad.embeddings, rtol=0, atol=0)


def test_the_predictor_never_sees_the_steps_it_predicts(trained_run) -> None:  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    k = 6
    held = data.split_subset("test")
    pred = MADGPredictor(res.model, loss=res.config.loss, steps=10)
    later = held.states.clone()
    later[:, k + 1 :] += 5.0  # another future
    other = replace(held, states=later, controls=None if held.controls is None else
                    held.controls + torch.arange(held.horizon).reshape(1, -1, 1, 1).ge(k))
    a, b = pred(*observe(held, k)), pred(*observe(other, k))
    assert torch.equal(a, b) and a.shape == (held.num_episodes, held.horizon - k,
                                             held.num_agents, held.state_dim)
    with pytest.raises(MadgError):
        MADGPredictor(res.model, steps=-1)
