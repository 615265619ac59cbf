"""Recurrent behaviour cloning: learns a known feedback policy from a tiny data set
(teacher forcing alone), is seeded, and rolls out increments where the dynamics are
unknown."""

from __future__ import annotations

import pytest
import torch
from test_behaviour_cloning import feedback_data, policy
from test_forecaster import memorise_data

from madg.data.dataset import Dataset
from madg.errors import DataError
from madg.evaluate.baselines import ConstantVelocity
from madg.evaluate.baselines.recurrent_bc import (
    RecurrentBCSettings,
    policy_targets,
    train_recurrent_bc,
)
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

SMALL = dict(hidden=32, pool=16, head=(32,), weight_decay=0.0, rotate=False)


@pytest.mark.parametrize("with_controls", [True, False])
def test_overfits_a_tiny_data_set(with_controls: bool):
    data = memorise_data()
    if not with_controls:
        data = Dataset(states=data.states, controls=None, params={}, split=data.split,
                       dt=data.dt, dynamics=data.dynamics, scenario=data.scenario)
    k = 4
    bc = train_recurrent_bc(data, RecurrentBCSettings(
        observed=k, epochs=300, patience=300, batch_size=4, lr=5e-3, rollout_weight=0.0,
        **SMALL))
    ev = evaluate_predictor(bc, data, EvaluationSettings(observed=k, split="train"))
    cv = evaluate_predictor(ConstantVelocity(), data,
                            EvaluationSettings(observed=k, split="train"))
    assert ev.ade < 0.05 * cv.ade, (ev.ade, cv.ade)
    # The learned controls are the feedback policy's along the data.
    x = data.states[:4]
    u, _ = bc.network(x[:, :-1, :, :2].float(), x[:, :-1, :, 2:].float())
    u = u * bc.network.target_scale
    torch.testing.assert_close(u.double(), policy(x[:, :-1]), atol=0.1, rtol=0)


def test_same_seed_same_numbers():
    data = feedback_data(episodes=20, horizon=16)
    s = RecurrentBCSettings(observed=4, epochs=3, patience=3, batch_size=4,
                            rollout_weight=1.0, seed=2, **SMALL)
    a, b = train_recurrent_bc(data, s), train_recurrent_bc(data, s)
    c = train_recurrent_bc(data, RecurrentBCSettings(**{**s.__dict__, "seed": 5}))
    ev = EvaluationSettings(observed=4)
    pa = evaluate_predictor(a, data, ev).predicted
    assert torch.equal(pa, evaluate_predictor(b, data, ev).predicted)
    assert a.history.val_ade == b.history.val_ade
    assert not torch.equal(pa, evaluate_predictor(c, data, ev).predicted)


def test_unknown_dynamics_learn_increments():
    data = feedback_data(episodes=20, horizon=16, with_controls=False)
    unknown = Dataset(states=data.states, controls=None, params={}, split=data.split,
                      dt=data.dt, dynamics="unknown", scenario="feedback")
    targets = policy_targets(unknown)
    torch.testing.assert_close(targets, data.states[:, 1:] - data.states[:, :-1])
    bc = train_recurrent_bc(unknown, RecurrentBCSettings(observed=4, epochs=2, patience=2,
                                                         batch_size=8, **SMALL))
    ev = evaluate_predictor(bc, unknown, EvaluationSettings(observed=4))
    assert ev.predicted.shape == (5, 12, 2, 4)


def test_unknown_dynamics_with_recorded_controls_learn_increments():
    """Found by fuzzing (`madg import` of states, 2-d controls and no dynamics name, then
    `madg evaluate --methods recurrent_bc`): the policy learned the recorded controls and
    the increment rollout added a 2-d control to a 4-d state (a torch size mismatch).
    Without a model the controls cannot be rolled out: the targets are increments."""
    data = feedback_data(episodes=20, horizon=16, with_controls=True)
    assert data.controls is not None and data.controls.shape[-1] != data.states.shape[-1]
    unknown = Dataset(states=data.states, controls=data.controls, params={},
                      split=data.split, dt=data.dt, dynamics="unknown", scenario="feedback")
    torch.testing.assert_close(policy_targets(unknown),
                               data.states[:, 1:] - data.states[:, :-1])
    bc = train_recurrent_bc(unknown, RecurrentBCSettings(observed=4, epochs=2, patience=2,
                                                         batch_size=8, **SMALL))
    ev = evaluate_predictor(bc, unknown, EvaluationSettings(observed=4))
    assert ev.predicted.shape == (5, 12, 2, 4)


def test_needs_a_validation_split():
    data = feedback_data(episodes=20, horizon=16)
    no_val = Dataset(states=data.states, controls=data.controls, params={},
                     split=torch.zeros(20, dtype=torch.long), dt=data.dt,
                     dynamics=data.dynamics, scenario="feedback")
    with pytest.raises(DataError):
        train_recurrent_bc(no_val, RecurrentBCSettings(observed=4, epochs=1))


def test_the_encoder_continues_a_split_prefix_exactly():
    # Training encodes steps 0..k once and continues from the hidden state; that must
    # equal one pass over the whole sequence (what a rollout's GRU state relies on).
    from madg.evaluate.baselines.recurrent_bc import RecurrentPolicy
    from madg.evaluate.baselines.scene_encoder import Scales

    torch.manual_seed(0)
    net = RecurrentPolicy(2, Scales(2.0, 1.0), torch.ones(2), hidden=16, pool=8)
    x = feedback_data(episodes=20, horizon=16).states[:3].float()
    p, v = x[..., :2], x[..., 2:]
    whole, _ = net(p, v)
    first, h = net(p[:, :5], v[:, :5])
    rest, _ = net(p[:, 5:], v[:, 5:], h)
    torch.testing.assert_close(torch.cat([first, rest], 1), whole)
