"""The empirical prior of the training split's parameters: the frame maps, the Gaussian
(against an independent log-density), that only the training split is read, that it
helps from a short prefix and that a wrong population fits worse (negative controls), and
`madg infer --prior` with its bad input."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from madg.cli.main import main
from madg.data.dataset import TEST, TRAIN, VAL, Dataset
from madg.data.io import save
from madg.errors import DataError
from madg.inverse.fit import InverseSettings, update_online
from madg.inverse.known import (
    builder_for,
    empirical_prior,
    fit_dataset,
    observations,
    prior_weights,
    recovery,
)
from madg.inverse.prior import (
    ParameterPrior,
    fit_prior,
    from_frame,
    initial_frames,
    to_frame,
)

CROSSING_SEED = 5
"""The seed of this module's data set (the ``crossing`` fixture, conftest.py)."""


def _held_out(data: Dataset) -> torch.Tensor:
    return torch.nonzero(data.split != TRAIN).flatten()[:6]


def test_frames_round_trip_and_follow_the_heading():
    g = torch.Generator().manual_seed(0)
    origin = torch.randn(5, 3, 2, generator=g, dtype=torch.float64)
    theta = torch.rand(5, 3, generator=g, dtype=torch.float64) * 2 * math.pi
    axis = torch.stack([theta.cos(), theta.sin()], -1)
    goals = torch.randn(5, 3, 2, generator=g, dtype=torch.float64) * 4
    local = to_frame(goals, origin, axis)
    assert torch.allclose(from_frame(local, origin, axis), goals, atol=1e-12)
    # A goal 3 m straight ahead is (3, 0); 2 m to the left is (0, 2).
    assert torch.allclose(to_frame(origin + 3 * axis, origin, axis)[..., 0], torch.full_like(
        theta, 3.0))
    left = torch.stack([-axis[..., 1], axis[..., 0]], -1)
    assert torch.allclose(to_frame(origin + 2 * left, origin, axis)[..., 1],
                          torch.full_like(theta, 2.0))
    # The frame follows the initial velocity; below min_speed, the first fast one.
    obs = torch.zeros(1, 3, 2, 4, dtype=torch.float64)
    obs[0, :, 0, 2:] = torch.tensor([0.0, 0.3])  # agent 0 moves up at 0.3 m/s
    obs[0, 1:, 1, 2:] = torch.tensor([[-0.2, 0.0], [0.0, 1.0]])  # agent 1: at rest, then left
    obs[0, 1:, 1, 0] = torch.tensor([0.5, 1.0])
    _, ax = initial_frames(obs, torch.ones(1, 3, 2, dtype=torch.bool), "double_integrator")
    assert torch.allclose(ax[0], torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64))
    # Never fast: the displacement from the first to the last observed position.
    obs[0, :, 1, 2:] = 0.0
    _, ax = initial_frames(obs, torch.ones(1, 3, 2, dtype=torch.bool), "double_integrator")
    assert torch.allclose(ax[0, 1], torch.tensor([1.0, 0.0], dtype=torch.float64))


def test_gaussian_matches_an_independent_log_density():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(5, 5, generator=g, dtype=torch.float64)
    cov = A @ A.T + 0.5 * torch.eye(5, dtype=torch.float64)
    mean = torch.randn(5, generator=g, dtype=torch.float64)
    z = torch.distributions.MultivariateNormal(mean, cov).sample((20000,))
    prior = fit_prior(z[:, :2].reshape(-1, 2, 2), z[:, 2:].exp().reshape(-1, 2, 3), floor=0.0)
    assert torch.allclose(prior.mean, mean, atol=0.05)
    assert torch.allclose(prior.covariance, cov, atol=0.15)
    exact = ParameterPrior(mean=mean, covariance=cov, episodes=1)
    x = torch.randn(4, 1, 5, generator=g, dtype=torch.float64)
    free = torch.ones(3, dtype=torch.bool)
    nlp = exact.neg_log_density(x[..., :2], x[..., 2:], free)
    ref = torch.distributions.MultivariateNormal(mean, cov).log_prob(x[:, 0])
    const = 0.5 * 5 * math.log(2 * math.pi) + 0.5 * torch.logdet(cov)
    assert torch.allclose(-nlp, ref + const, atol=1e-10)
    # A fixed weight is marginalised out: the density of the remaining coordinates.
    free[1] = False
    keep = [0, 1, 2, 4]
    marg = torch.distributions.MultivariateNormal(mean[keep], cov[keep][:, keep])
    nlp = exact.neg_log_density(x[..., :2], x[..., 2:], free)
    const = 0.5 * 4 * math.log(2 * math.pi) + 0.5 * torch.logdet(cov[keep][:, keep])
    assert torch.allclose(-nlp, marg.log_prob(x[:, 0, keep]) + const, atol=1e-10)
    pts = exact.sigma_points(3)
    assert torch.allclose(pts[0], mean) and torch.allclose(pts[1] + pts[2], 2 * mean)


def test_the_prior_reads_the_training_split_only(crossing):
    data, _ = crossing
    base = empirical_prior(data, 10)
    assert base.episodes == int((data.split == TRAIN).sum())
    # The crossing's goals lie on the initial heading, 6 to 8 m ahead (the generator's
    # geometry), which the prior has learned.
    assert 6.0 < float(base.mean[0]) < 8.0 and abs(float(base.mean[1])) < 0.1
    held = data.split != TRAIN
    garbage = {k: v.clone() for k, v in data.params.items()}
    garbage["goal"][held] = 1e3
    garbage["weights"][held] = 1e-3
    other = empirical_prior(replace(data, params=garbage), 10)
    assert torch.equal(other.mean, base.mean) and torch.equal(other.covariance,
                                                              base.covariance)
    # The check can fail: the same change on the training split moves the prior.
    moved = {k: v.clone() for k, v in data.params.items()}
    moved["goal"][~held] += 1.0
    assert not torch.allclose(empirical_prior(replace(data, params=moved), 10).mean,
                              base.mean)
    none = replace(data, split=torch.where(held, data.split, torch.full_like(data.split, VAL)))
    with pytest.raises(DataError, match="no training episodes"):
        empirical_prior(none, 10)


S = InverseSettings(starts=1, steps=12)


def test_the_prior_helps_from_a_short_prefix_and_a_wrong_one_hurts(crossing):
    data, _ = crossing
    ep = _held_out(data)
    obs = observations(data, ep, 10)
    right = empirical_prior(data, 10)
    with_prior = recovery(fit_dataset(data, ep, obs, S, prior=right), data, ep)
    without = recovery(fit_dataset(data, ep, obs, S, prior=None), data, ep)
    assert float(with_prior.goal_error.median()) < 0.8
    assert float(with_prior.goal_error.median()) < 0.5 * float(without.goal_error.median())
    # Negative control: a prior of a shifted population (goals 3 m further along).
    shift = torch.zeros_like(right.mean)
    shift[0] = 3.0
    wrong = ParameterPrior(right.mean + shift, right.covariance, right.episodes)
    shifted = recovery(fit_dataset(data, ep, obs, S, prior=wrong), data, ep)
    assert float(shifted.goal_error.median()) > 2 * float(with_prior.goal_error.median())
    # Online: one more step, warm-started from these estimates with the same prior, moves
    # little and stays as good.
    res = fit_dataset(data, ep, obs, S, prior=right)
    upd = update_online(res, builder_for(data), observations(data, ep, 11), data.dt,
                        data.dynamics, prior_weights(data), S, steps=4, prior=right)
    assert upd.observed == 11
    assert float(recovery(upd, data, ep).goal_error.median()) < 0.8
    # Negative control: shuffled observations (the agents' prefixes of other episodes).
    mixed = fit_dataset(data, ep, obs.roll(1, 0), S, prior=right)
    assert float(recovery(mixed, data, ep).goal_error.median()) > 3 * float(
        with_prior.goal_error.median())


def test_madg_infer_prior_flag_and_bad_input(crossing, tmp_path, capsys):
    data, path = crossing
    runs = {}
    for prior in ("empirical", "none"):
        assert main(["infer", str(path), "--observed", "10", "--split", "val", "--steps", "4",
                     "--starts", "1", "--prior", prior, "--json"]) == 0
        runs[prior] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert runs[prior]["prior"] == prior
    assert runs["empirical"]["goal_error_median"] < runs["none"]["goal_error_median"]
    # No training episodes: --prior empirical is a one-line error, auto says it falls back.
    no_train = tmp_path / "no_train.h5"
    save(replace(data, split=torch.full_like(data.split, TEST)), no_train)
    args = ["infer", str(no_train), "--observed", "10", "--steps", "1", "--starts", "1"]
    assert main([*args, "--prior", "empirical"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no training episodes" in err[0]
    assert main([*args, "--json"]) == 0
    out = capsys.readouterr()
    assert "no empirical prior" in out.err and json.loads(out.out)["prior"] == "none"
    assert main([*args, "--threads", "0"]) == 1
