"""The baselines on data made by madg's own generator (the default ``crossing``
scenario and the prior work's ``maxent-madg``), through the protocol."""

from __future__ import annotations

import pytest
import torch

from madg.data.scenarios import data_game
from madg.evaluate.baselines import (
    BCSettings,
    ConstantVelocity,
    Oracle,
    train_behaviour_cloning,
)
from madg.evaluate.baselines.oracle import generation_noise, receding_window
from madg.evaluate.protocol import EvaluationSettings, collision_radius, evaluate_predictor

generate = pytest.importorskip("madg.data.generate")


@pytest.fixture(scope="module")
def crossing():
    s = generate.GenerateSettings(scenario="crossing", episodes=8, horizon=30,
                                  split=(0.5, 0.25, 0.25), seed=3)
    return generate.generate(s)


def test_settings_are_read_from_the_generator(crossing):
    assert receding_window(crossing) is None  # full-horizon data
    # ECE samples at the generator's temperature, the scenario's radius (this reads the
    # generator's settings layout: {"generate": {...}, "scenario": {...}}).
    tau = crossing.settings["generate"]["temperature"]
    assert crossing.settings["generate"]["sampling"] == "ece"
    assert generation_noise(crossing) == (None, pytest.approx(tau))
    assert collision_radius(crossing) == pytest.approx(crossing.settings["scenario"]["radius"])
    game = data_game(crossing)
    assert game.horizon == 30 and game.agents[0].cost.names[-1] == "control_effort"
    effort = crossing.settings["scenario"]["control_effort"]
    assert bool((game.params[0]["weights"][:, -1] == effort).all())
    torch.testing.assert_close(game.params[1]["goal"], crossing.params["goal"][:, 1])


def test_oracle_is_the_noise_floor_of_the_crossing(crossing):
    settings = EvaluationSettings(observed=10)
    oracle = evaluate_predictor(Oracle(crossing), crossing, settings, method="oracle")
    cv = evaluate_predictor(ConstantVelocity(), crossing, settings, method="cv")
    bc = evaluate_predictor(train_behaviour_cloning(crossing, BCSettings(steps=100)), crossing,
                            settings, method="bc")
    assert oracle.ade < 0.1 and oracle.ade < 0.2 * cv.ade
    assert bc.ade == bc.ade and oracle.goal_reach_rate is not None


def test_maxent_madg_data_are_receding_with_isotropic_noise():
    s = generate.GenerateSettings(scenario="maxent-madg", episodes=2, horizon=4, seed=0)
    data = generate.generate(s)
    assert receding_window(data) == 10
    assert generation_noise(data)[0] == pytest.approx(1.0)
    # The rebuilt game's reference is the generator's (straight lines from x0).
    game = data_game(data)
    x0 = data.states[:, 0].reshape(2, -1)
    ref = game.params[0]["reference"]
    assert ref.shape[1] >= data.horizon + 10 + 1
    torch.testing.assert_close(ref[:, 0], x0[:, :4])


def test_mairl_rebuilds_the_generators_maxent_madg_game():
    # Noise-free demonstrations: at the true weights MA-IRL's model rollouts (receding,
    # the rebuilt game) reproduce them, so the feature mismatch vanishes; a wrong
    # reference or window would not.
    from madg.evaluate.baselines import dataset_demonstrations, dataset_game_builder
    from madg.evaluate.baselines.mairl import MAIRLSettings, RolloutSettings, mairl

    s = generate.GenerateSettings(scenario="maxent-madg", episodes=2, horizon=15,
                                  sampling="mean", seed=1)
    data = generate.generate(s)
    demos = dataset_demonstrations(data)
    make = dataset_game_builder(data)
    assert make(data.params["weights"][:1], None).horizon == 10
    true = data.params["weights"][0]
    res = mairl(demos, make, true, MAIRLSettings(
        iterations=1, rollout=RolloutSettings(rollouts=1, control_noise=0.0)))
    assert float(res.mismatch.abs().max()) < 1e-3
    torch.testing.assert_close(res.weights[0], true, atol=0.05, rtol=0)
