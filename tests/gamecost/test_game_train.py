"""Training through the equilibrium, prediction by solving the learned game, transfer
across N, state-only data and the N-agent crossing scenario."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from madg.data.dataset import Dataset
from madg.data.scenarios import get_scenario
from madg.errors import MadgError, NonFiniteError
from madg.evaluate.protocol import EvaluationSettings, PredictionInfo, evaluate_predictor
from madg.game.dynamics import DoubleIntegrator
from madg.learn import game_train
from madg.learn.game_checkpoint import load_game_model, save_game_model
from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
from madg.learn.game_train import GameTrainSettings, train_game_cost
from madg.solve.ilq import SolverSettings


def _data(E: int = 8, T: int = 12, N: int = 2, controls: bool = True,
          dynamics: str = "double_integrator", seed: int = 0) -> Dataset:
    """Agents heading to the origin with noisy proportional-derivative controls."""
    g = torch.Generator().manual_seed(seed)
    f = DoubleIntegrator(0.1)
    x = torch.cat([3 * torch.randn(E, N, 2, generator=g), torch.zeros(E, N, 2)], -1)
    xs, us = [x], []
    for _ in range(T):
        u = -0.8 * x[..., :2] - 1.5 * x[..., 2:] + 0.3 * torch.randn(E, N, 2, generator=g)
        x = f(x, u)
        xs.append(x)
        us.append(u)
    split = torch.zeros(E, dtype=torch.long)
    split[-2:] = 2
    return Dataset(states=torch.stack(xs, 1), controls=torch.stack(us, 1) if controls else None,
                   params={"goal": torch.zeros(E, N, 2)}, split=split, dt=0.1,
                   dynamics=dynamics, scenario="synthetic")


FAST = GameTrainSettings(epochs=3, batch_size=3, hidden=16, embedding_dim=4)
PRED = GamePredictorSettings(fit_steps=5, pad=5, solver=SolverSettings(max_iterations=20))


def test_training_lowers_the_likelihood_loss_and_is_reproducible() -> None:
    data = _data()
    a = train_game_cost(data, GameTrainSettings(epochs=6, batch_size=3, hidden=16,
                                                embedding_dim=4))
    assert a.history[-1].nll < a.history[0].nll
    b = train_game_cost(data, GameTrainSettings(epochs=6, batch_size=3, hidden=16,
                                                embedding_dim=4))
    assert [h.nll for h in a.history] == [h.nll for h in b.history]
    c = train_game_cost(data, GameTrainSettings(epochs=6, batch_size=3, hidden=16,
                                                embedding_dim=4, seed=1))
    assert [h.nll for h in a.history] != [h.nll for h in c.history]


def test_predictor_runs_the_protocol_and_transfers_to_more_agents() -> None:
    data = _data()
    model = train_game_cost(data, FAST)
    predictor = GamePredictor(model, PRED)
    ev = evaluate_predictor(predictor, data, EvaluationSettings(observed=4), method="game")
    assert ev.predicted.shape == (2, 8, 2, 4) and torch.isfinite(ev.predicted).all()
    three = _data(N=3, seed=1)
    ev3 = evaluate_predictor(predictor, three, EvaluationSettings(observed=4), method="game")
    assert ev3.predicted.shape == (2, 8, 3, 4) and ev3.ade == ev3.ade
    receding = GamePredictor(model, GamePredictorSettings(fit_steps=3, pad=5, receding=4,
                                                          window=6))
    ev_r = evaluate_predictor(receding, data, EvaluationSettings(observed=4))
    assert torch.isfinite(ev_r.predicted).all()


def test_state_only_data_trains_with_inverted_or_latent_controls() -> None:
    known = train_game_cost(_data(controls=False), FAST)
    assert not known.learned_dynamics and all(h.nll == h.nll for h in known.history)
    unknown = _data(controls=False, dynamics="unknown")
    model = train_game_cost(unknown, FAST)
    assert model.learned_dynamics and model.control_dim == 2
    assert all(torch.isfinite(torch.tensor([h.nll, h.dynamics])).all() for h in model.history)
    ev = evaluate_predictor(GamePredictor(model, PRED), unknown, EvaluationSettings(observed=4))
    assert torch.isfinite(ev.predicted).all()


def test_goal_conditioned_mode_uses_the_data_goals() -> None:
    data = _data()
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=4, hidden=8,
                                                    embedding_dim=2, goal_conditioned=True))
    ev = evaluate_predictor(GamePredictor(model, PRED, data=data), data,
                            EvaluationSettings(observed=4))
    assert torch.isfinite(ev.predicted).all()


def test_anchored_mode_trains_and_predicts_from_each_prefix_start(tmp_path: Path) -> None:
    """The anchored cost reads each episode's first state in training and each
    prefix's first state in prediction: moving only the prefixes' first step (the
    anchor) moves the prediction of a model trained anchored."""
    data = _data()
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=4, hidden=8,
                                                    embedding_dim=2, anchored=True))
    assert model.cost.spec.anchored and torch.all(model.cost.anchor_std > 1e-3)
    predictor = GamePredictor(model, PRED, data=data)
    ev = evaluate_predictor(predictor, data, EvaluationSettings(observed=4))
    assert torch.isfinite(ev.predicted).all()
    obs = data.states[:3, :5].float()
    info = PredictionInfo(observed=4, steps=5, dt=data.dt, dynamics=data.dynamics,
                          scenario=data.scenario, episodes=torch.arange(3),
                          controls=None if data.controls is None else data.controls[:3, :4])
    e = predictor.fit_embeddings(obs, info)
    moved = obs.clone()
    moved[:, 0, :, 0] += 1.0
    a = predictor.predict_from(obs, e, 5)
    b = predictor.predict_from(moved, e, 5)
    assert (a - b).abs().max() > 1e-4
    path = save_game_model(model, tmp_path / "anchored.pt")  # the checkpoint keeps it
    again = GamePredictor(load_game_model(path), PRED, data=data)
    torch.testing.assert_close(again.predict_from(obs, e, 5), a)


def test_anchored_auto_is_a_choice_only_where_the_controls_are_latent() -> None:
    """"auto" (the default): with latent controls the plain and the anchored cost of the
    physics gauge are both candidates of the val-based selection; in the innovation
    gauge, with recorded controls, and in one call of train_game_cost, off."""
    from madg.learn.game_select import candidates

    one = GameTrainSettings(epochs=1, batch_size=4, hidden=8, embedding_dim=2, restarts=1)
    assert one.anchored == "auto"
    latent = _data(controls=False, dynamics="unknown")
    assert not train_game_cost(latent, one).cost.spec.anchored
    fixed = dataclasses.replace(one, latent_gauge="physics")
    assert [(lab, a) for lab, _, a, _ in candidates(latent, fixed)] == [
        ("plain", False), ("anchored", True)]
    assert [a for _, _, a, _ in candidates(_data(), one)] == [False]  # recorded controls
    both = [(lab, g, a) for lab, g, a, _ in candidates(latent, one)]
    assert both == [("physics", "physics", False), ("physics, anchored", "physics", True),
                    ("innovation", "innovation", False)]  # the innovation gauge: plain
    innovation = dataclasses.replace(one, latent_gauge="innovation")
    assert [a for _, _, a, _ in candidates(latent, innovation)] == [False]
    on = dataclasses.replace(fixed, anchored=True)
    assert [a for _, _, a, _ in candidates(latent, on)] == [True]
    assert [a for _, _, a, _ in candidates(_data(), on)] == [True]
    from madg.learn.game_select import train_game_model

    model, _, sel = train_game_model(latent, one)  # no val episodes: nothing to choose on
    assert sel is not None and sel.reason.startswith("no val episodes")
    assert (sel.latent_gauge, sel.anchored, sel.val_ade) == ("physics", False, {})
    assert not model.cost.spec.anchored and model.settings.anchored is False
    with pytest.raises(MadgError, match="anchored must be bool or 'auto', got 'yes'"):
        GameTrainSettings(anchored="yes")  # type: ignore[arg-type]


def test_a_non_finite_epoch_is_replayed_once_with_a_smaller_step(monkeypatch) -> None:
    calls = {"n": 0}
    real = game_train.game_log_likelihood

    def flaky(*args, **kw):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        out = real(*args, **kw)
        if calls["n"] <= 3:  # the whole first epoch
            return type(out)(out.log_prob * float("nan"), out.ok, out.shift)
        return out

    monkeypatch.setattr(game_train, "game_log_likelihood", flaky)
    lines: list[str] = []
    model = train_game_cost(_data(), FAST, log=lines.append)
    assert any("recovered" in s for s in lines)
    assert len(model.history) == FAST.epochs and model.history[0].recovered

    def broken(*args, **kw):  # type: ignore[no-untyped-def]
        out = real(*args, **kw)
        return type(out)(out.log_prob * float("nan"), out.ok, out.shift)

    monkeypatch.setattr(game_train, "game_log_likelihood", broken)
    lines = []
    with pytest.raises(NonFiniteError, match="epoch 0") as err:
        train_game_cost(_data(), FAST, log=lines.append)
    assert "\n" not in str(err.value)  # one line for the command's error
    assert sum("recovered" in s for s in lines) == 1  # one replay, said, then the stop


def test_an_epoch_of_one_non_finite_step_is_not_a_trained_epoch(monkeypatch) -> None:
    """Found by fuzzing (`madg train-game --epochs 1` on 5 episodes of positions in the
    10^5 range): an epoch whose only step was non-finite counted as trained, with nll
    0.0 (0 / 1). It is now replayed, then stops with a one-line error on the data."""
    real = game_train.game_log_likelihood

    def broken(*args, **kw):  # type: ignore[no-untyped-def]
        out = real(*args, **kw)
        return type(out)(out.log_prob * float("nan"), out.ok, out.shift)

    monkeypatch.setattr(game_train, "game_log_likelihood", broken)
    one_step = GameTrainSettings(epochs=1, batch_size=8, hidden=16, embedding_dim=4)
    with pytest.raises(NonFiniteError, match="1 of 1 steps") as err:
        train_game_cost(_data(), one_step)
    assert "units" not in str(err.value)  # states of a few metres: no hint on units
    big = _data()
    big = Dataset(states=big.states * 1e4, controls=big.controls * 1e4, params=big.params,
                  split=big.split, dt=big.dt, dynamics=big.dynamics, scenario=big.scenario)
    with pytest.raises(NonFiniteError, match="check their units"):
        train_game_cost(big, one_step)


def test_non_finite_fitted_embeddings_are_predicted_with_the_mean(monkeypatch) -> None:
    data = _data()
    model = train_game_cost(data, FAST)
    predictor = GamePredictor(model, PRED)
    real = predictor.fit_embeddings

    def nan_first(*args, **kw):  # type: ignore[no-untyped-def]
        e = real(*args, **kw).clone()
        e[0, 1] = float("nan")
        return e

    seen: list[torch.Tensor] = []
    solve = predictor.predict_from

    def record(observed, embeddings, *args, **kw):  # type: ignore[no-untyped-def]
        seen.append(embeddings)
        return solve(observed, embeddings, *args, **kw)

    monkeypatch.setattr(predictor, "fit_embeddings", nan_first)
    monkeypatch.setattr(predictor, "predict_from", record)
    ev = evaluate_predictor(predictor, data, EvaluationSettings(observed=4))
    assert torch.isfinite(ev.predicted).all()
    assert predictor.report.nonfinite_embeddings == 1
    line = predictor.report.unconverged_line()
    assert line is not None and "1 agents' fitted embeddings were not finite" in line
    # the agent's row is the mean embedding; the other rows are the fit's
    used = seen[-1]
    torch.testing.assert_close(used[0, 1], model.mean_embedding().to(used))
    assert bool(torch.isfinite(used).all())


@pytest.mark.parametrize("N", [2, 3, 4])
def test_crossing_scenario_with_n_agents(N: int) -> None:
    sc = get_scenario("crossing")
    cfg = sc.configure(num_agents=N)
    u = torch.rand(5, sc.draws(cfg), generator=torch.Generator().manual_seed(0))
    ep = sc.build(cfg, u)
    assert ep.x0.shape == (5, 4 * N) and ep.params["goal"].shape == (5, N, 2)
    start = ep.x0.reshape(5, N, 4)[..., :2]
    # every straight path passes within crossing_region * sqrt(2) of its crossing point
    goal = ep.params["goal"]
    mid = start + 0.5 * (goal - start)
    assert float((mid.mean(1, keepdim=True) - mid).norm(dim=-1).max()) < 2.5
    assert ep.game.num_agents == N
    if N == 2:
        assert sc.draws(cfg) == 17  # the two-agent crossing is unchanged


@pytest.mark.parametrize("field,value", [
    ("lr", -1.0), ("embedding_lr", math.nan), ("clip", 0.0), ("control_noise", -1.0),
    ("recovery_lr_factor", 0.0), ("max_recoveries", -1), ("dynamics_hidden", 0),
    ("restarts", 0), ("temperature", math.nan), ("batch_size", 0), ("window", 0),
    ("dynamics", "magic"), ("lr", math.inf)])
def test_settings_refuse_bad_values_with_a_madg_error(field, value) -> None:
    """Found by fuzzing `madg train-game`'s flags: --restarts 0, --temperature nan and
    --batch-size 0 were ValueError tracebacks, and --lr -1, --clip 0, --control-noise -1
    trained without a word."""
    with pytest.raises(MadgError, match=field):
        GameTrainSettings(**{field: value})
