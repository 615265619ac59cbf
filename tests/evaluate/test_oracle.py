"""The oracle re-plans with the true game: on noise-free data it reproduces the rest of
each episode (its error is the noise floor); MA-IRL's predictor runs through the same
machinery with fitted parameters."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.data.dataset import Dataset
from madg.data.scenarios import data_game
from madg.errors import DataError
from madg.evaluate.baselines import (
    ConstantVelocity,
    MAIRLPredictor,
    MAIRLSettings,
    Oracle,
    OracleSettings,
    RolloutSettings,
)
from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
from madg.game.library import MAXENT_MADG_WEIGHTS, maxent_madg_game, navigation_game
from madg.solve import simulate, simulate_receding, solve_game

F64 = torch.float64
GOALS = torch.tensor([[[2.0, 0.5], [2.0, -0.5]], [[1.5, 1.0], [2.5, -1.0]]], dtype=F64)
WEIGHTS = torch.tensor([[[1.0, 0.1, 0.5], [1.0, 0.1, 0.5]], [[1.0, 0.2, 0.3], [0.8, 0.1, 0.5]]],
                       dtype=F64)
X0 = torch.tensor([[-2.0, 0.5, 0, 0, -2.0, -0.5, 0, 0], [-2.0, 0.3, 0.5, 0, -2.0, -0.8, 0.5, 0]],
                  dtype=F64)
EFFORT = 0.1


@pytest.fixture(scope="module")
def navigation() -> tuple[Dataset, Dataset]:
    """Two 20-step navigation episodes: the ECE mean (noise-free) and an ECE sample."""
    game = navigation_game(GOALS, WEIGHTS, horizon=20, dt=0.1, control_effort=EFFORT)
    sol = solve_game(game, X0)
    assert bool(sol.converged.all())
    noisy = simulate(game, sol, temperature=0.05, generator=torch.Generator().manual_seed(0))

    def dataset(states: torch.Tensor, controls: torch.Tensor) -> Dataset:
        return Dataset(
            states=states.reshape(2, 21, 2, 4),
            controls=controls.reshape(2, 20, 2, 2),
            params={"goal": GOALS, "weights": WEIGHTS},
            split=torch.tensor([2, 2]),
            dt=0.1,
            dynamics="double_integrator",
            scenario="crossing",
            settings={"control_effort": EFFORT, "radius": 0.25},
        )

    return dataset(sol.states, sol.controls), dataset(noisy.states, noisy.controls)


def test_oracle_reproduces_noise_free_navigation(navigation):
    clean, _ = navigation
    settings = EvaluationSettings(observed=6)
    oracle = evaluate_predictor(Oracle(clean), clean, settings, method="oracle")
    assert oracle.ade < 2e-3  # the solver's tolerance, nothing else
    cv = evaluate_predictor(ConstantVelocity(), clean, settings)
    assert cv.ade > 50 * oracle.ade  # negative control: a wrong model is far off


def test_oracle_is_the_noise_floor(navigation):
    _, noisy = navigation
    settings = EvaluationSettings(observed=6)
    oracle = evaluate_predictor(Oracle(noisy), noisy, settings)
    cv = evaluate_predictor(ConstantVelocity(), noisy, settings)
    assert 0 < oracle.ade < 0.5 * cv.ade


def test_oracle_rejects_another_data_set(navigation):
    clean, _ = navigation
    other = replace(clean, states=clean.states + 0.1)
    with pytest.raises(DataError, match="another data set"):
        evaluate_predictor(Oracle(clean), other, EvaluationSettings(observed=6))


def test_oracle_replans_receding_horizon_data():
    # MaxEnt-MADG's crossing, re-planned every step with a short window, noise-free.
    x0 = torch.tensor([[-1.5, 0.0, 1.33, 0.0, 0.0, -1.5, 1.33, torch.pi / 2]], dtype=F64)
    T, W = 10, 4
    w = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=F64).unsqueeze(0)
    data = Dataset(
        states=torch.zeros(1, T + 1, 2, 4, dtype=F64),
        controls=None,
        params={"weights": w},
        split=torch.tensor([2]),
        dt=0.1,
        dynamics="unicycle",
        scenario="maxent-madg",
        settings={"window": W, "radius": 0.25},
    )
    data = replace(data, states=x0.reshape(1, 1, 2, 4).expand(1, T + 1, 2, 4).clone())
    game = data_game(data)  # its reference: straight lines from x0
    roll = simulate_receding(game, x0, steps=T, window=W, control_noise=0.0)
    data = replace(data, states=roll.states.reshape(1, T + 1, 2, 4))
    ev = evaluate_predictor(Oracle(data), data, EvaluationSettings(observed=3))
    assert ev.ade < 2e-3
    # Re-planning over the whole remaining horizon is another policy: visibly different.
    resolve = Oracle(data, OracleSettings(mode="resolve"))
    assert evaluate_predictor(resolve, data, EvaluationSettings(observed=3)).ade > 10 * ev.ade


def test_scenario_game_matches_the_library_games(navigation):
    clean, _ = navigation
    game = data_game(clean)
    assert game.horizon == 20 and game.num_agents == 2
    torch.testing.assert_close(game.params[1]["goal"], GOALS[:, 1])
    effort = torch.full((2, 1), EFFORT, dtype=F64)
    torch.testing.assert_close(game.params[0]["weights"], torch.cat([WEIGHTS[:, 0], effort], -1))
    x0 = torch.tensor([[-4.0, 0.0, 1.33, 0.0, 0.0, -4.0, 1.33, torch.pi / 2]], dtype=F64)
    ref = maxent_madg_game(x0, horizon=5).params[0]["reference"]
    mm = Dataset(states=x0.reshape(1, 1, 2, 4).expand(1, 6, 2, 4).clone(), controls=None,
                 params={"weights": torch.ones(1, 2, 3, dtype=F64)}, split=torch.tensor([2]),
                 dt=0.1, dynamics="unicycle", scenario="maxent-madg")
    torch.testing.assert_close(data_game(mm).params[0]["reference"][:, :6], ref)
    unknown = replace(clean, params={"weights": WEIGHTS}, scenario="imported")
    with pytest.raises(DataError, match="no game is known"):
        data_game(unknown)


def test_mairl_predictor_runs_through_the_protocol(navigation):
    _, noisy = navigation
    fast = MAIRLSettings(iterations=2, schedule="simultaneous",
                         rollout=RolloutSettings(mode="closed_loop", rollouts=4,
                                                 control_noise=None, temperature=0.05))
    ev = evaluate_predictor(MAIRLPredictor(noisy, fast), noisy, EvaluationSettings(observed=6),
                            method="mairl")
    assert ev.predicted.shape == (2, 14, 2, 4) and ev.ade == ev.ade  # finite, not NaN
    with pytest.raises(ValueError):
        MAIRLPredictor(noisy, fast, goals="extrapolate")
