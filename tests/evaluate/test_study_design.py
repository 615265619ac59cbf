"""The study's design of issue 13: two generator seeds of the data set (per data set and
pooled), the curve against k (a method fitted for one k is fitted once per k), the
selection of methods, and the collision target's interval."""

from __future__ import annotations

import pytest
import torch

from madg.errors import InvalidValueError
from madg.evaluate.study import Results, RunKey, StudySettings, report_order
from madg.evaluate.study.run import pool_data_seeds
from madg.evaluate.study.settings import FULL_CURVE_KS, K_FITTED
from madg.evaluate.study.targets import targets


def test_two_data_seeds_run_every_method_on_each_and_the_curves_once() -> None:
    s = StudySettings(seeds=1, data_seeds=2, baselines=("oracle", "cv_least_squares"),
                      ablations=("no_ece",), mairl=False, curve_ks=(5, 10))
    keys = report_order(s)
    assert keys == [RunKey("madg"), RunKey("oracle"), RunKey("cv_least_squares"),
                    RunKey("cv_least_squares", observed=5),
                    RunKey("madg", data=1), RunKey("oracle", data=1),
                    RunKey("cv_least_squares", data=1), RunKey("madg", "no_ece")]
    assert len(set(keys)) == len(keys)
    assert RunKey("oracle", data=1).job_name == "oracle (seed 0, data set 1)"
    assert RunKey("forecaster", observed=5).job_name == "forecaster (seed 0, k = 5)"


def test_pooling_concatenates_each_seeds_episodes_over_the_data_sets() -> None:
    a, b = Results(), Results()
    for part, vals in ((a, [[1.0, 2.0], [3.0, 4.0]]), (b, [[5.0], [7.0]])):
        for seed_vals in vals:
            part.add_episodes("m", "ade", seed_vals)
            part.add("m", "ade", sum(seed_vals) / len(seed_vals))
    a.add_episodes("ablation:x", "ade", [9.0, 9.0])  # only the first data set has it
    a.settings["m"], b.settings["m"] = {"window": 2}, {"window": 3}
    pooled = pool_data_seeds([a, b])
    assert pooled.episodes["m"]["ade"] == [[1.0, 2.0, 5.0], [3.0, 4.0, 7.0]]
    assert pooled.values["m"]["ade"] == [1.5, 3.5, 5.0, 7.0]
    assert pooled.episodes["ablation:x"]["ade"] == [[9.0, 9.0]]
    assert a.episodes["m"]["ade"] == [[1.0, 2.0], [3.0, 4.0]]  # the parts are unchanged
    assert pooled.settings == {"m": {"window": 2}, "m (data set 1)": {"window": 3}}
    assert pool_data_seeds([a]) is a


def test_the_full_study_has_two_data_seeds_and_the_curve_and_methods_select() -> None:
    full = StudySettings(full=True).resolved()
    assert full.data_seeds == 2 and full.curve_ks == FULL_CURVE_KS == (5, 10, 20, 30)
    default = StudySettings().resolved()
    assert default.data_seeds == 1 and default.curve_ks == () and default.trains_madg
    # the learned game's restarts: 2 in the full and the default study, and the
    # study's budget reaches the method (fit_method's settings)
    from madg.evaluate.study.methods import method_settings

    assert full.game_restarts == 2 and default.game_restarts == 2
    assert method_settings(full).game_restarts == 2
    assert method_settings(default).game_restarts == 2
    # the early choice of a restart is the study's (validated on its data), not the
    # library's default
    from madg.learn.game_train import GameTrainSettings

    assert method_settings(default).game_restart_epochs == 12
    assert method_settings(StudySettings(game_restart_epochs=None)).game_restart_epochs is None
    assert GameTrainSettings().restart_epochs is None
    with pytest.raises(InvalidValueError, match="game_restart_epochs"):
        StudySettings(game_restart_epochs=0)
    chosen = StudySettings(methods=("forecaster", "oracle"), full=True).resolved()
    assert chosen.baselines == ("forecaster", "oracle") and not chosen.trains_madg
    assert StudySettings(methods=("madg_mean_embedding",)).resolved().baselines == ()
    assert StudySettings(methods=("madg_mean_embedding",)).trains_madg
    with pytest.raises(InvalidValueError, match="unknown methods.*choose from madg"):
        StudySettings(methods=("bogus",))
    with pytest.raises(InvalidValueError, match="data_seeds"):
        StudySettings(data_seeds=0)
    assert set(K_FITTED) >= {"forecaster", "recurrent_bc", "cv_least_squares"}


@pytest.mark.slow
def test_a_method_fitted_for_one_k_is_fitted_once_per_k_on_the_curve() -> None:
    from madg.data.generate import generate
    from madg.evaluate.study.experiments import baseline_job, curve_job
    from madg.evaluate.study.settings import generate_settings

    s = StudySettings(quick=True, curve_ks=(5, 10, 20)).resolved()
    data = generate(generate_settings(s))
    main = baseline_job(data, s, RunKey("cv_least_squares"))
    assert [int(r[0]) for r in main.curves["cv_least_squares"]["k_curve"]] == [10]
    at5 = curve_job(data, s, RunKey("cv_least_squares", observed=5))
    (row,) = at5.curves["cv_least_squares"]["k_curve"]
    assert int(row[0]) == 5 and row[2] <= row[1] <= row[3]
    assert at5.settings["cv_least_squares (k = 5)"]  # the window chosen at k = 5
    any_k = baseline_job(data, s, RunKey("constant_velocity"))
    assert [int(r[0]) for r in any_k.curves["constant_velocity"]["k_curve"]] == [5, 10]


def _collisions(pred: list[int], data: list[int], n: int) -> Results:
    res = Results()
    c, d = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    c[pred], d[data] = 1.0, 1.0
    res.add_episodes("learned_game", "collision", c)
    res.add_episodes("learned_game", "collision_excess", c - d)
    return res


@pytest.mark.parametrize(("pred", "data", "n", "verdict"), [
    ([11, 16, 17], [11, 16, 17], 50, "undecided"),  # the bootstrap said [0, 0]: "met"
    (list(range(12)) * 1, list(range(12)), 400, "met"),
    (list(range(20)), [0, 1, 2], 50, "missed")])
def test_the_collision_target_is_decided_by_a_paired_score_interval(pred: list[int],
                                                                    data: list[int], n: int,
                                                                    verdict: str) -> None:
    rows = [t for t in targets(_collisions(pred, data, n)) if "collision" in t.target]
    assert [t.verdict for t in rows] == [verdict]


def test_the_study_options_reach_every_data_set_of_its_scenario_and_shifts_add_theirs() -> None:
    import json

    from madg.evaluate.study.settings import StudySettings, generate_settings

    s = StudySettings(options='{"goal_weight": [0.25, 4.0], "crossing_angle": [60, 100]}',
                      population=20)
    gs = generate_settings(s, seed=3)
    assert gs.population == 20 and gs.seed == 3
    assert json.loads(gs.options) == {"goal_weight": [0.25, 4.0], "crossing_angle": [60, 100]}
    # A shift's own options win; another scenario keeps only the options it has.
    shift = json.loads(generate_settings(s, options='{"crossing_angle": [120, 170]}').options)
    assert shift == {"goal_weight": [0.25, 4.0], "crossing_angle": [120, 170]}
    circle = generate_settings(s, scenario="circle", agents=4)
    assert json.loads(circle.options) == {"goal_weight": [0.25, 4.0]}
    # The default study's generation settings are as they always were.
    assert generate_settings(StudySettings()).options == ""
    assert generate_settings(StudySettings()).population is None


def test_the_study_notes_learned_game_prediction_solves_that_did_not_converge() -> None:
    from madg.evaluate.study.experiments import _note_unconverged
    from madg.evaluate.study.results import Results, RunKey
    from madg.learn.game_predictor import GamePredictor, PredictionReport

    p = object.__new__(GamePredictor)  # the report is all the note reads
    key = RunKey("learned_game", seed=1)
    res = Results()
    p.report = PredictionReport(not_converged=0, solves=1, games=50)
    _note_unconverged(p, key, res)
    assert res.notes == []
    p.report = PredictionReport(not_converged=3, solves=1, games=50)
    _note_unconverged(p, key, res)
    assert res.notes == [f"{key.job_name}: 3 of 50 prediction solves did not converge "
                         "(each predicts the iterate closest to an equilibrium)"]
    _note_unconverged(object(), key, res)  # another method: nothing
    assert len(res.notes) == 1
