"""The amortised embedding encoder: it learns the embeddings from the prefixes (against
the mean embedding, with a negative control), is permutation invariant over the other
agents, serves any N, and survives the checkpoint; the predictor uses it by default and
falls back to the candidate starts without it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from madg.errors import DataError
from madg.evaluate.protocol import EvaluationSettings, PredictionInfo, evaluate_predictor
from madg.learn.game_checkpoint import load_game_model, save_game_model
from madg.learn.game_encoder import EmbeddingEncoder, EncoderSettings, train_embedding_encoder
from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
from madg.learn.game_train import GameModel, GameTrainSettings, train_game_cost
from madg.solve.ilq import SolverSettings
from madg.testing import goal_seeking

ENC = EncoderSettings(hidden=16, min_observed=4, max_observed=10, epochs=120, patience=30,
                      batch_size=16, lr=1e-2, holdout=0.25, likelihood_epochs=0)


def _model_with_known_embeddings(seed: int = 0, shuffle: bool = False) -> tuple:
    """A game model (untrained cost) whose training embeddings are each agent's goal
    (what its prefix reveals), or, shuffled, another episode's (what it does not)."""
    data = goal_seeking(E=100, T=12, N=2, seed=seed, val=0.1, test=0.1)
    model = train_game_cost(data, GameTrainSettings(epochs=0, hidden=8, embedding_dim=2))
    tr = data.split_subset("train")
    e = tr.params["goal"].float()
    if shuffle:
        e = e[torch.randperm(e.shape[0], generator=torch.Generator().manual_seed(1))]
    model.embeddings = e
    return data, model


def test_encoder_learns_the_embeddings_better_than_the_mean() -> None:
    data, model = _model_with_known_embeddings()
    res = train_embedding_encoder(model, data, ENC)
    m = res.metrics
    assert m.holdout_mse < 0.4 * m.mean_embedding_mse, m  # measured: 0.18x
    assert m.mse_by_k[10] <= m.mse_by_k[4] * 1.2  # more steps do not hurt
    std = res.encoder.residual_std
    assert std.shape == (7, 2) and bool((std > 0).all())
    # the same seed gives the same encoder
    again = train_embedding_encoder(model, data, ENC)
    x = data.states[:4, :8].float()
    torch.testing.assert_close(again.encoder(x), res.encoder(x))


def test_prefix_embeddings_equal_the_encoders_with_and_without_the_feature_cache() -> None:
    """PrefixEmbeddings computes each k's features once for every episode: the
    embeddings of any episodes equal the encoder's on their prefixes, bit for bit, and
    so do those of the uncached path (a budget too small for the features)."""
    from madg.learn.game_encoder import PrefixEmbeddings

    data = goal_seeking(E=12, T=12, N=3, seed=2)
    states = data.states.float()
    torch.manual_seed(0)
    enc = EmbeddingEncoder(data.state_dim, 2, float(data.dt), hidden=8, min_observed=3,
                           max_observed=9)
    enc.fit_normalisation(states)
    cached, direct = PrefixEmbeddings(enc, states), PrefixEmbeddings(enc, states, budget=0)
    assert cached.cached and not direct.cached
    episodes = torch.tensor([7, 0, 3, 3])
    for k in (3, 6, 9):
        want = enc(states[episodes, : k + 1])
        assert torch.equal(cached(episodes, k), want)
        assert torch.equal(direct(episodes, k), want)
    # gradients reach the encoder's parameters through the cached features
    cached(episodes, 5).sum().backward()
    assert all(p.grad is not None for p in enc.parameters())


def test_encoder_on_unrelated_embeddings_does_not_beat_the_mean() -> None:
    """Negative control: embeddings of other episodes are not in the prefixes."""
    data, model = _model_with_known_embeddings(shuffle=True)
    m = train_embedding_encoder(model, data, ENC).metrics
    assert m.holdout_mse > 0.8 * m.mean_embedding_mse, m


def test_encoding_is_permutation_invariant_over_the_others_and_serves_any_n() -> None:
    torch.manual_seed(0)
    enc = EmbeddingEncoder(4, 3, 0.1, hidden=8, min_observed=2, max_observed=6).double()
    x = goal_seeking(E=3, T=8, N=3, seed=4).states
    out = enc(x[:, :7])
    swapped = enc(x[:, :7][:, :, [0, 2, 1]])
    torch.testing.assert_close(swapped[:, 0], out[:, 0])  # agent 0: others swapped
    torch.testing.assert_close(swapped[:, 1:], out[:, [2, 1]])  # the others follow
    assert enc(x[:, :4, :1]).shape == (3, 1, 3)  # a lone agent
    assert enc(goal_seeking(E=2, T=8, N=4, seed=5).states[:, :5]).shape == (2, 4, 3)
    # a longer prefix than trained uses its first max_observed + 1 steps
    torch.testing.assert_close(enc(x), enc(x[:, :7]))
    # negative control: moving another agent changes agent 0's encoding
    moved = x[:, :7].clone()
    moved[:, :, 1, :2] += 1.0
    assert not torch.allclose(enc(moved)[:, 0], out[:, 0])
    with pytest.raises(DataError, match="states of 4 entries"):
        enc(x[..., :3])


def _tiny_model() -> tuple:
    data = goal_seeking(E=20, T=10, N=2, seed=2, val=0.1, test=0.2)
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=4, hidden=8,
                                                    embedding_dim=2))
    return data, model


def test_checkpoint_round_trip_with_and_without_the_encoder(tmp_path: Path) -> None:
    data, model = _tiny_model()
    plain = load_game_model(save_game_model(model, tmp_path / "plain.pt"))
    assert plain.encoder is None
    model.encoder = train_embedding_encoder(model, data, ENC).encoder
    back = load_game_model(save_game_model(model, tmp_path / "enc.pt"))
    assert isinstance(back.encoder, EmbeddingEncoder)
    x = data.states[:3, :8].float()
    torch.testing.assert_close(back.encoder(x), model.encoder(x))
    torch.testing.assert_close(back.encoder.residual_std, model.encoder.residual_std)
    # a version-1 file (written before the encoder) loads without one
    raw = torch.load(tmp_path / "enc.pt", weights_only=True)
    del raw["encoder"]
    raw["version"] = 1
    torch.save(raw, tmp_path / "v1.pt")
    assert load_game_model(tmp_path / "v1.pt").encoder is None


def _evaluate(model: GameModel, settings: GamePredictorSettings, data, k: int = 4):
    p = GamePredictor(model, settings)
    return p, evaluate_predictor(p, data, EvaluationSettings(observed=k), method="game")


def test_predictor_uses_the_encoder_by_default_and_falls_back_without() -> None:
    data, model = _tiny_model()
    fast = GamePredictorSettings(pad=4, candidates=2, solver=SolverSettings(max_iterations=10))
    p0, ev0 = _evaluate(model, fast, data)  # no encoder: candidate starts and a fit
    assert not p0.uses_encoder() and len(p0.report.fit_losses) == 30
    model.encoder = train_embedding_encoder(model, data, ENC).encoder
    p1, ev1 = _evaluate(model, fast, data)
    assert p1.uses_encoder() and p1.report.fit_losses == []  # the encoder alone
    assert torch.isfinite(ev1.predicted).all() and ev1.predicted.shape == ev0.predicted.shape
    observed = data.states[data.split == 2][:, :5]
    info = PredictionInfo(observed=4, episodes=torch.nonzero(data.split == 2).flatten(),
                          steps=6, dt=data.dt, dynamics=data.dynamics, scenario="",
                          controls=data.controls[data.split == 2][:, :4])
    torch.testing.assert_close(p1.fit_embeddings(observed, info),
                               model.encoder(observed.float()))
    p2, _ = _evaluate(model, GamePredictorSettings(pad=4, fit_steps=3), data)
    assert len(p2.report.fit_losses) == 3  # encoder start, fitted under its prior
    p3, _ = _evaluate(model, GamePredictorSettings(pad=4, start="candidates", candidates=2,
                                                   fit_steps=2), data)
    assert not p3.uses_encoder()
    # transfer: the 2-agent model and its encoder on 3-agent data
    three = goal_seeking(E=10, T=10, N=3, seed=3, val=0.1, test=0.3)
    _, ev3 = _evaluate(model, fast, three)
    assert ev3.predicted.shape[2] == 3 and torch.isfinite(ev3.predicted).all()
    model.encoder = None
    with pytest.raises(DataError, match="no embedding encoder"):
        GamePredictor(model, GamePredictorSettings(start="encoder")).uses_encoder()


def _prefix_nll(model: GameModel, data, enc: EmbeddingEncoder, k: int) -> float:
    """-log p per entry of the whole demonstrations of ``data`` with e = enc(prefix)."""
    from madg.learn.game_likelihood import game_log_likelihood
    from madg.learn.game_train import demonstrated_controls

    x = data.states.float()
    u = demonstrated_controls(data).float()
    with torch.no_grad():
        lik = game_log_likelihood(model.cost, model.jacobians(), x, u, enc(x[:, : k + 1]),
                                  None, model.settings.temperature)
    assert bool(lik.ok.all())
    return float(-lik.log_prob.sum() / lik.log_prob.numel() / u.shape[-1])


def test_likelihood_fine_tuning_lowers_the_held_out_episodes_nll() -> None:
    """Fine-tuning the encoder through the game (its equilibrium likelihood of the whole
    demonstrations) beats regression only on episodes neither saw; it starts from the
    regression's encoder, and with zero epochs it is the regression."""
    data = goal_seeking(E=120, T=12, N=2, seed=3, val=0.2, test=0.0)
    model = train_game_cost(data, GameTrainSettings(epochs=15, hidden=16, embedding_dim=2,
                                                    batch_size=16))
    reg = train_embedding_encoder(model, data, ENC)
    tuned = train_embedding_encoder(model, data, EncoderSettings(
        **{**ENC.__dict__, "likelihood_epochs": 15, "likelihood_lr": 3e-3}))
    m = tuned.metrics
    assert reg.metrics.holdout_nll is None and m.likelihood_epochs == 15
    assert m.regression_nll is not None and m.holdout_nll is not None
    assert m.holdout_nll < m.regression_nll, m  # the encoder's own held-out episodes
    val = data.split_subset("val")
    before = _prefix_nll(model, val, reg.encoder, 6)
    after = _prefix_nll(model, val, tuned.encoder, 6)
    assert after < before - 0.01, (before, after)
    # the game's networks are untouched and remain trainable
    assert all(p.requires_grad for p in model.cost.parameters())


def test_a_deferred_fine_tuning_gives_the_one_call_encoder_bit_for_bit() -> None:
    """train_embedding_encoder(finetune=False) then finish_embedding_encoder is the
    single call, parameter for parameter and in the residual scale; before it finishes,
    the encoder is the regression's with a residual scale of its own."""
    from madg.learn.game_encoder import finish_embedding_encoder

    data = goal_seeking(E=60, T=12, N=2, seed=3, val=0.2, test=0.0)
    model = train_game_cost(data, GameTrainSettings(epochs=15, hidden=16, embedding_dim=2,
                                                    batch_size=16))
    s = EncoderSettings(**{**ENC.__dict__, "epochs": 30, "likelihood_epochs": 3,
                           "likelihood_lr": 3e-3})
    once = train_embedding_encoder(model, data, s)
    deferred = train_embedding_encoder(model, data, s, finetune=False)
    regression = train_embedding_encoder(model, data, EncoderSettings(
        **{**s.__dict__, "likelihood_epochs": 0}))
    assert once.pending is None and deferred.pending is not None
    assert deferred.metrics.likelihood_epochs == 0 and deferred.metrics.holdout_nll is None
    for a, b in zip(deferred.encoder.state_dict().values(),
                    regression.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)  # the regression's encoder, residual scale included
    done = finish_embedding_encoder(deferred, model)
    assert done.pending is None and done.metrics.likelihood_epochs == 3
    assert done.metrics.holdout_nll == once.metrics.holdout_nll
    changed = False
    for (k, a), b, r in zip(done.encoder.state_dict().items(),
                            once.encoder.state_dict().values(),
                            regression.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
        changed |= not torch.equal(a, r)
    assert changed  # the fine-tuning moved it (else the comparison proves nothing)
    assert finish_embedding_encoder(done, model) is done
