"""Online embeddings for new agents: fitting on the first k steps beats the mean
embedding on the agents' later steps; known agents keep theirs; mismatches fail."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.errors import DataError
from madg.learn.adapt import adapt, prediction_errors
from madg.learn.config import LossConfig
from madg.testing import goal_seeking


def test_fitted_embedding_beats_the_mean_embedding_on_held_out_agents(trained_run) -> None:  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    held = data.split_subset("test")
    k = 6
    out = adapt(res.model, held, observed=k, steps=100, lr=0.05, loss=res.config.loss)
    assert bool(out.fitted.all())  # per-episode embeddings: every test agent is new
    fitted, mean = out.errors(), out.errors(initial=True)
    assert fitted["ade"] < 0.7 * mean["ade"]
    assert fitted["fde"] < 0.7 * mean["fde"]
    # per agent: most held-out agents are predicted better on their later steps
    err = (out.predicted[:, k + 1 :, :, :2] - out.states[:, k + 1 :, :, :2]).norm(dim=-1).mean(1)
    err0 = (out.predicted_initial[:, k + 1 :, :, :2] - out.states[:, k + 1 :, :, :2]
            ).norm(dim=-1).mean(1)
    assert float((err < err0).double().mean()) > 0.7
    # the fit changed only the embeddings: the first k+1 states are the data's
    torch.testing.assert_close(out.predicted[:, : k + 1], out.states[:, : k + 1])
    assert out.losses[-1] < out.losses[0]
    # networks are frozen: the model's parameters did not move
    before = {n: p.detach().clone() for n, p in res.model.named_parameters()}
    adapt(res.model, held, observed=k, steps=5, loss=res.config.loss)
    for n, p in res.model.named_parameters():
        assert torch.equal(p, before[n]), n


def test_adaptation_uses_all_losses_when_asked_and_restarts_are_deterministic(trained_run) -> None:  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    held = data.split_subset("test")
    a = adapt(res.model, held, observed=6, steps=20, restarts=3, seed=1, terms="all",
              loss=res.config.loss)
    b = adapt(res.model, held, observed=6, steps=20, restarts=3, seed=1, terms="all",
              loss=res.config.loss)
    torch.testing.assert_close(a.embeddings, b.embeddings, rtol=0, atol=0)
    assert torch.isfinite(a.predicted).all()


def test_known_identities_keep_their_embeddings() -> None:
    from madg.learn.config import ModelConfig, TrainConfig
    from madg.learn.train import train

    data = goal_seeking(E=30, T=8, identities=5)
    cfg = TrainConfig(model=ModelConfig(policy_hidden=16, policy_layers=1, cost_hidden=8,
                                        cost_layers=1, dynamics="known", embedding_dim=3),
                      epochs=1, batch_size=64, val_observed=3, dtype="float64")
    res = train(data, cfg)
    held = data.split_subset("test")
    out = adapt(res.model, held, observed=3, steps=10, loss=cfg.loss)
    assert not bool(out.fitted.any())
    table = res.model.embeddings.weight.detach()
    lookup = {a: k for k, a in enumerate(res.spec.identities)}
    ids = held.agent_ids
    assert ids is not None
    expect = table[torch.tensor([[lookup[int(a)] for a in row] for row in ids.tolist()])]
    torch.testing.assert_close(out.embeddings, expect)
    refit = adapt(res.model, held, observed=3, steps=10, loss=cfg.loss, refit_known=True)
    assert bool(refit.fitted.all()) and not torch.equal(refit.embeddings, expect)


def test_adaptation_rejects_data_that_does_not_fit(trained_run) -> None:  # type: ignore[no-untyped-def]
    data, res, _ = trained_run
    held = data.split_subset("test")
    with pytest.raises(DataError, match="observed steps"):
        adapt(res.model, held, observed=held.horizon)
    wide = replace(held, states=torch.cat([held.states, held.states[..., :1]], -1))
    with pytest.raises(DataError, match="state size"):
        adapt(res.model, wide)
    three = goal_seeking(E=4, T=16, N=3)
    if not res.model.any_agents:
        with pytest.raises(DataError, match="agents"):
            adapt(res.model, three)
    with pytest.raises(DataError, match="dt"):
        adapt(res.model, replace(held, dt=0.2))
    assert prediction_errors(held.states, held.states, 3)["ade"] == 0.0
    assert LossConfig().weights["correction"] == LossConfig().ece


def test_impossible_fit_settings_raise_madg_errors(trained_run) -> None:
    from madg.errors import InvalidValueError

    data, result, _ = trained_run
    for steps, lr in ((-1, 0.05), (5, 0.0), (5, -1.0)):
        with pytest.raises(InvalidValueError, match="steps >= 0 and a finite lr > 0"):
            adapt(result.model, data.split_subset("test"), observed=4, steps=steps, lr=lr)


def test_adapt_json_is_strict_json(tmp_path) -> None:
    """A diverged number is written as null, never as a bare NaN (not JSON)."""
    import json
    import math

    from madg.learn.checkpoint import write_json

    write_json(tmp_path / "a.json", {"fitted": {"ade": math.nan, "fde": math.inf}, "k": [1.5]})
    text = (tmp_path / "a.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {
        "fitted": {"ade": None, "fde": None}, "k": [1.5]}
