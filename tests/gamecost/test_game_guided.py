"""The guided step: the amortised policy imitates the learned game's ECE policy."""

from __future__ import annotations

import torch

from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.learn.game_guided import (
    GuidedPredictor,
    GuidedSettings,
    teacher_labels,
    train_guided_policy,
)
from madg.learn.game_predictor import GamePredictor, GamePredictorSettings
from madg.learn.game_train import GameTrainSettings, train_game_cost
from madg.solve.ilq import SolverSettings
from madg.testing import goal_seeking

FAST = GameTrainSettings(epochs=3, batch_size=4, hidden=16, embedding_dim=4)
SOLVER = SolverSettings(max_iterations=20, tolerance=1e-3)


def test_the_policy_imitates_the_learned_games_equilibrium() -> None:
    data = goal_seeking(E=10, T=12, N=2, seed=0)
    model = train_game_cost(data, FAST)
    s = GuidedSettings(steps=400, batch_size=256, hidden=32, solver=SOLVER)
    # the labels are the ECE mean: on the path (no perturbation) the equilibrium's controls
    x, e, to_go, u, _ = teacher_labels(model, data, s)
    E, T = model.embeddings.shape[0], data.horizon
    assert x.shape[0] == (1 + s.copies) * E * T and bool(torch.isfinite(u).all())
    assert float(to_go.min()) == 1.0 and float(to_go.max()) == T
    r = train_guided_policy(model, data, s)
    assert sum(r.losses[-20:]) / 20 < 0.2 * sum(r.losses[:20]) / 20
    # rolled out from the training starts, the policy follows the equilibrium path,
    # much closer than the zero-control rollout does (negative control)
    train = data.split_subset("train")
    x0 = train.states[:, 0].float()
    sol = GamePredictor(model, GamePredictorSettings(solver=SOLVER)).solve(
        x0, model.embeddings, T)
    eq = sol.states[:, 1:].reshape(E, T, 2, 4).float()
    mine = r.policy.rollout(model, x0, model.embeddings, T)
    zero = [x0]
    for _ in range(T):
        zero.append(model.dynamics(zero[-1], x0.new_zeros(E, 2, 2)))
    zero_x = torch.stack(zero[1:], 1)
    err = (mine[..., :2] - eq[..., :2]).norm(dim=-1).mean()
    err0 = (zero_x[..., :2] - eq[..., :2]).norm(dim=-1).mean()
    assert float(err) < 0.5 * float(err0), (float(err), float(err0))
    # same seed, same numbers
    assert train_guided_policy(model, data, s).losses == r.losses


def test_guided_predictor_runs_the_protocol() -> None:
    data = goal_seeking(E=10, T=12, N=2, seed=1)
    model = train_game_cost(data, FAST)
    r = train_guided_policy(model, data, GuidedSettings(steps=50, hidden=16, solver=SOLVER))
    fitter = GamePredictor(model, GamePredictorSettings(fit_steps=5, pad=5, solver=SOLVER))
    ev = evaluate_predictor(GuidedPredictor(model, r.policy, fitter), data,
                            EvaluationSettings(observed=4), method="guided")
    assert ev.predicted.shape == (2, 8, 2, 4) and bool(torch.isfinite(ev.predicted).all())
