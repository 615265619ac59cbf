"""Known-features inverse games: recovery of goals (and what of the weights is
identifiable) with the whole trajectory observed, negative controls (a wrong feature set,
shuffled observations), the path loss with positions and missing steps, the online mode,
the predictor, `madg infer`, and bad input."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from madg.cli.main import main
from madg.data.dataset import Dataset
from madg.errors import MadgError
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.inverse.fit import InverseSettings, fit_private_parameters, update_online
from madg.inverse.known import (
    builder_for,
    empirical_prior,
    fit_dataset,
    observations,
    prior_weights,
    recovery,
)
from madg.inverse.predictor import InversePredictor
from madg.solve import SolverSettings

CROSSING_SEED = 3
"""The seed of this module's data set (the ``crossing`` fixture, conftest.py)."""


FULL = InverseSettings(steps=100, starts=1, start_distances=(0.0,), learning_rate=0.05)


def _test_episodes(data: Dataset, count: int = 6) -> torch.Tensor:
    return torch.arange(count)


def test_recovery_with_the_whole_trajectory_observed(crossing):
    """Goals are identified to a few cm and the weights' direction to a median cosine of
    0.99 (what one noisy demonstration identifies: the fit is at least as likely as the
    truth on most episodes, so the optimiser is not what separates them;
    benchmarks/weight_identifiability.py --recovery)."""
    data, _ = crossing
    ep = _test_episodes(data)
    obs = observations(data, ep, data.horizon)
    res = fit_dataset(data, ep, obs, FULL)
    assert res.loss_kind == "likelihood" and bool(res.converged.all())
    rec = recovery(res, data, ep)
    assert float(rec.goal_error.median()) <= 0.05
    assert float(rec.weight_cosine.median()) >= 0.99
    # The objective at the true parameters (no step from them), with the fit's prior.
    prior = empirical_prior(data, data.horizon, floor=FULL.prior_floor,
                            min_speed=FULL.frame_min_speed)
    truth = (data.params["goal"][ep], data.params["weights"][ep])
    at_truth = fit_private_parameters(builder_for(data), obs, data.dt, data.dynamics,
                                      prior_weights(data), replace(FULL, steps=0),
                                      initial=truth, prior=prior)
    assert float((res.loss <= at_truth.loss).double().mean()) >= 2 / 3
    # Negative control: shuffled observations (another episode's trajectory) give
    # estimates far from these episodes' truths.
    shuffled = fit_dataset(data, ep, obs.roll(1, 0), FULL)
    rec_s = recovery(shuffled, data, ep)
    assert float(rec_s.goal_error.median()) > 10 * float(rec.goal_error.median())


def test_wrong_feature_set_fits_worse(crossing):
    """Without the inverse-distance feature (its weight pinned near zero) the same data
    are less likely at the optimum."""
    data, _ = crossing
    ep = _test_episodes(data, 3)
    obs = observations(data, ep, data.horizon)
    right = fit_dataset(data, ep, obs, FULL, prior=None)  # the same (weak) prior as wrong's
    prior = prior_weights(data).clone()
    prior[:, 1] = 1e-6
    wrong = fit_private_parameters(builder_for(data), obs, data.dt, data.dynamics, prior, FULL,
                                   fixed=torch.tensor([False, True, False]))
    assert bool((wrong.loss > right.loss).all())


def test_path_loss_positions_noise_missing_and_online(crossing):
    data, _ = crossing
    ep = _test_episodes(data, 3)
    s = InverseSettings(steps=20, starts=2, start_distances=(0.0, 2.0), learning_rate=0.1,
                        solver=SolverSettings(tolerance=1e-4))
    obs = observations(data, ep, 50, positions=True, noise=0.02, missing=0.2, seed=1)
    assert bool(torch.isnan(obs).any())
    res = fit_dataset(data, ep, obs, s)
    assert res.loss_kind == "path" and res.start_losses.shape == (3, 2)
    rec = recovery(res, data, ep)
    # Noisy positions with gaps, near the end of the episodes: goals within ~0.1 m.
    assert float(rec.goal_error.median()) < 0.15
    # Online: a longer prefix, warm-started from the estimates, a few steps.
    more = observations(data, ep, 51, positions=True, noise=0.02, seed=1)
    upd = update_online(res, builder_for(data), more, data.dt, data.dynamics,
                        prior_weights(data), s, steps=5)
    assert upd.observed == 51 and upd.start_losses.shape == (3, 1)
    assert float(recovery(upd, data, ep).goal_error.median()) < 0.15


def test_predictor_in_the_protocol(crossing):
    data, _ = crossing
    pred = InversePredictor(data, InverseSettings(steps=5, starts=1))
    ev = evaluate_predictor(pred, data.subset(torch.arange(4)),
                            EvaluationSettings(observed=50, split="all"),
                            method="inverse game (known features)")
    assert ev.ade < 1.0 and pred.last[0].goals.shape == (4, 2, 2)


def test_madg_infer_command(crossing, tmp_path, capsys):
    _, path = crossing
    out = tmp_path / "est.json"
    assert main(["infer", str(path), "--observed", "55", "--split", "all", "--steps", "3",
                 "--starts", "1", "--out", str(out), "--json"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("episodes", "observed", "goal_error_median", "weight_cosine_median", "ade",
              "fde", "seconds"):
        assert k in line
    rows = json.loads(out.read_text())["estimates"]
    assert len(rows) == 2 * line["episodes"] and "goal_true" in rows[0]


def test_bad_input(crossing, tmp_path, capsys):
    data, path = crossing
    ep = torch.arange(2)
    assert main(["infer", str(path), "--observed", str(data.horizon)]) == 1  # k >= T
    assert main(["infer", str(path), "--observed", "0"]) == 1
    assert "error" in capsys.readouterr().err
    obs = observations(data, ep, 10)
    with pytest.raises(MadgError):  # wrong N
        fit_dataset(data, ep, obs[:, :, :1], FULL)
    with pytest.raises(MadgError):  # wrong state size
        fit_dataset(data, ep, obs[..., :3], FULL)
    bad = obs.clone()
    bad[:, 1] = float("nan")
    with pytest.raises(MadgError):  # steps 0 and 1 needed
        fit_dataset(data, ep, bad, FULL)
    inf = obs.clone()
    inf[0, 5, 0, 0] = float("inf")
    with pytest.raises(MadgError):
        fit_dataset(data, ep, inf, FULL)
    unknown = Dataset(states=data.states, controls=None, params={}, split=data.split,
                      dt=data.dt, dynamics=data.dynamics, scenario="imported")
    with pytest.raises(MadgError, match="learned model"):
        fit_dataset(unknown, ep, obs, FULL)


def test_degenerate_observations_fail_per_episode_not_the_fit(crossing):
    """Found by fuzzing `madg import` + `madg infer` (an exported crossing file with its
    states zeroed): agents on top of each other make the likelihood's gradient NaN, and
    BFGS stepped to NaN goals, which the game refused ("params[0]['goal'] contains NaN").
    A non-finite evaluation is now a failed one: those episodes do not move, the others
    fit as before."""
    data, _ = crossing
    ep = torch.arange(4)
    obs = observations(data, ep, 10)
    settings = replace(FULL, steps=6)
    clean = fit_dataset(data, ep, obs, settings)
    bad = obs.clone()
    bad[:2] = 0.0  # episodes 0 and 1: every agent at the origin, at rest
    res = fit_dataset(data, ep, bad, settings)
    assert bool(torch.isfinite(res.goals).all()) and bool(torch.isfinite(res.weights).all())
    torch.testing.assert_close(res.goals[2:], clean.goals[2:])
