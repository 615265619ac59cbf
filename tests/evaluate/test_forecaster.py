"""The social forecaster overfits a tiny data set, is seeded, ranks K modes; best-of-K
metrics are never worse than any one sample; the scene encoder's pooling is invariant to
the order of the other agents; rotations commute with the dynamics."""

from __future__ import annotations

import math

import pytest
import torch
from test_behaviour_cloning import feedback_data

from madg.data.dataset import Dataset
from madg.evaluate import metrics as M
from madg.evaluate import sampling
from madg.evaluate.baselines.forecaster import ForecasterSettings, train_forecaster
from madg.evaluate.baselines.scene_encoder import (
    Scales,
    SceneEncoder,
    rotate_controls,
    rotate_states,
)
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.game.dynamics import DoubleIntegrator, Unicycle

F64 = torch.float64


def memorise_data(episodes: int = 4, horizon: int = 16) -> Dataset:
    """A few training episodes whose copies form the validation split, so early stopping
    watches the training error itself."""
    base = feedback_data(episodes=episodes + 10, horizon=horizon).subset(
        torch.arange(episodes))
    both = torch.cat([torch.arange(episodes), torch.arange(episodes)])
    d = base.subset(both)
    split = torch.tensor([0] * episodes + [1] * episodes)
    return Dataset(states=d.states, controls=d.controls, params={}, split=split, dt=d.dt,
                   dynamics=d.dynamics, scenario="memorise")


def test_overfits_a_tiny_data_set_to_near_zero_error():
    data = memorise_data()
    k = 4
    fc = train_forecaster(data, ForecasterSettings(
        observed=k, epochs=400, patience=400, batch_size=4, lr=5e-3, weight_decay=0.0,
        rotate=False, hidden=32, pool=16, seed=0))
    ev = evaluate_predictor(fc, data, EvaluationSettings(observed=k, split="train"))
    # The agents travel ~1-2 m over the predicted steps; constant velocity misses by far.
    from madg.evaluate.baselines import ConstantVelocity

    cv = evaluate_predictor(ConstantVelocity(), data, EvaluationSettings(observed=k,
                                                                         split="train"))
    assert ev.ade < 0.02 and ev.ade < 0.05 * cv.ade, (ev.ade, cv.ade)
    assert fc.history.best_val_ade == pytest.approx(ev.ade, rel=1e-3, abs=1e-5)


def test_same_seed_same_numbers():
    data = feedback_data(episodes=20, horizon=16)
    s = ForecasterSettings(observed=4, epochs=3, patience=3, batch_size=4, hidden=16,
                           pool=8, seed=3)
    a, b = train_forecaster(data, s), train_forecaster(data, s)
    c = train_forecaster(data, ForecasterSettings(**{**s.__dict__, "seed": 4}))
    ev = EvaluationSettings(observed=4)
    pa, pb = evaluate_predictor(a, data, ev).predicted, evaluate_predictor(b, data, ev).predicted
    assert torch.equal(pa, pb) and a.history.val_ade == b.history.val_ade
    assert not torch.equal(pa, evaluate_predictor(c, data, ev).predicted)


def test_k_modes_best_of_k_is_no_worse_than_any_sample():
    data = feedback_data(episodes=20, horizon=16)
    fc = train_forecaster(data, ForecasterSettings(observed=4, modes=3, epochs=4, patience=4,
                                                   batch_size=4, hidden=16, pool=8))
    ev = sampling.evaluate_samples(fc, data, 3, EvaluationSettings(observed=4))
    assert ev.samples.shape == (5, 3, 12, 2, 4)
    target = ev.target
    for s in range(3):
        one = ev.samples[:, s]
        per_episode = M.position_errors(one, target).mean(dim=(1, 2))
        assert bool((ev.episode_min_ade <= per_episode + 1e-12).all())
        final = M.position_errors(one, target)[:, -1].mean(-1)
        assert bool((ev.episode_min_fde <= final + 1e-12).all())
    # The deterministic prediction is the top-ranked mode.
    det = evaluate_predictor(fc, data, EvaluationSettings(observed=4)).predicted
    torch.testing.assert_close(det, ev.samples[:, 0])
    with pytest.raises(ValueError):
        fc.sample(data.states[:2, :5], _info(data, 4), 4)


def _info(data: Dataset, k: int):
    from madg.evaluate.protocol import observe

    return observe(data, k, torch.arange(2))[1]


def test_best_of_k_metrics_on_random_samples():
    g = torch.Generator().manual_seed(0)
    samples = torch.randn(6, 5, 8, 3, 4, generator=g, dtype=F64)
    target = torch.randn(6, 8, 3, 4, generator=g, dtype=F64)
    for joint in (True, False):
        torch.testing.assert_close(sampling.min_ade(samples, target, joint),
                                   M.min_ade(samples, target, joint))
    each = torch.stack([M.ade(samples[:, s], target) for s in range(5)])
    assert float(sampling.min_ade(samples, target)) <= float(each.min())
    # Marginal (per-agent choice) is never worse than joint; one sample is plain ADE/FDE.
    assert float(sampling.min_ade(samples, target, joint=False)) <= float(
        sampling.min_ade(samples, target))
    assert float(sampling.min_fde(samples, target, joint=False)) <= float(
        sampling.min_fde(samples, target))
    torch.testing.assert_close(sampling.min_fde(samples[:, :1], target),
                               M.fde(samples[:, 0], target))
    # A perfect sample among bad ones gives zero.
    with_truth = torch.cat([samples, target.unsqueeze(1)], dim=1)
    assert float(sampling.min_ade(with_truth, target)) == 0.0


def test_pooling_is_invariant_to_the_order_of_the_other_agents():
    g = torch.Generator().manual_seed(0)
    enc = SceneEncoder(3, Scales(2.0, 1.0), hidden=8, pool=8)
    p, v = torch.randn(2, 2, 5, 3, 2, generator=g)
    ctx, _ = enc(p, v)
    perm = [0, 2, 1]
    ctx_p, _ = enc(p[:, :, perm], v[:, :, perm])
    H = enc.hidden_size + enc.pool_size
    torch.testing.assert_close(ctx_p[:, :, 0, :H], ctx[:, :, 0, :H])  # ego 0 unchanged
    torch.testing.assert_close(ctx_p[:, :, 1, :H], ctx[:, :, 2, :H])  # agents follow
    # Negative control: the other agents' relative positions do change ego 0's context.
    p2 = p.clone()
    p2[:, :, 1] += 1.0
    assert not torch.allclose(enc(p2, v)[0][:, :, 0, :H], ctx[:, :, 0, :H])


@pytest.mark.parametrize("model", [DoubleIntegrator(0.1), Unicycle(0.1)])
def test_rotations_commute_with_the_dynamics(model):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 3, 2, 4, generator=g, dtype=F64)
    u = torch.randn(4, 3, 2, 2, generator=g, dtype=F64)
    angle = 2 * math.pi * torch.rand(4, generator=g, dtype=F64)
    name = model.name
    lhs = model(rotate_states(x, angle, name), rotate_controls(u, angle, name))
    torch.testing.assert_close(lhs, rotate_states(model(x, u), angle, name))
    back = rotate_states(rotate_states(x, angle, name), -angle, name)
    torch.testing.assert_close(back, x)
