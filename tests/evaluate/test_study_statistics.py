"""The study's statistics and budgets: per-episode values averaged over seeds, targets
whose verdict can fail, matched-budget ablations, the full study's settings, the
methods' names."""

from __future__ import annotations

import pytest
import torch

from madg.errors import InvalidValueError
from madg.evaluate import statistics as S
from madg.evaluate.study import ABLATIONS, Results, StudySettings
from madg.evaluate.study.intervals import (
    band_verdict,
    bound_verdict,
    comparisons,
    episode_values,
    strongest_baseline,
)
from madg.evaluate.study.settings import ALL_ABLATIONS, BASELINES, ablation_config
from madg.evaluate.study.targets import targets


def _results(**ade: list[list[float]]) -> Results:
    res = Results()
    for method, per_seed in ade.items():
        res.episodes[method] = {"ade": per_seed}
        for v in per_seed:
            res.add(method, "ade", sum(v) / len(v))
    return res


def _noisy(mean: float, n: int = 60, seed: int = 0) -> list[float]:
    g = torch.Generator().manual_seed(seed)
    return (mean + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)).tolist()


def test_episode_values_average_each_episode_over_the_seeds() -> None:
    res = _results(m=[[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])
    assert episode_values(res, "m", "ade").tolist() == [2.0, 3.0, 4.0]
    other = _results(m=[[0.0, 0.0, 0.0]])
    res.merge(other)
    assert episode_values(res, "m", "ade").tolist() == pytest.approx([4 / 3, 2.0, 8 / 3])
    assert episode_values(res, "missing", "ade") is None


def test_bound_and_band_verdicts_are_met_missed_or_undecided() -> None:
    iv = S.percentile_interval(torch.tensor(_noisy(1.0)))
    assert bound_verdict(iv, 1.5) == "met" and bound_verdict(iv, 0.5) == "missed"
    assert bound_verdict(iv, 1.0) == "undecided"
    assert bound_verdict(iv, 0.5, upper=False) == "met"
    small = S.percentile_interval(torch.tensor(_noisy(0.0)))
    assert band_verdict(small, 0.05) == "met"
    assert band_verdict(S.percentile_interval(torch.tensor(_noisy(0.3))), 0.05) == "missed"


@pytest.mark.parametrize(("learned", "verdict"), [(0.5, "met"), (0.6, "undecided"),
                                                  (1.5, "missed")])
def test_the_ceiling_target_can_be_met_missed_or_undecided(learned: float,
                                                           verdict: str) -> None:
    # Ceiling 0.48: the bound 1.25 x 0.48 = 0.6 sits inside a learned game's interval at 0.6.
    res = _results(learned_game=[_noisy(learned, seed=1)], inverse_game=[_noisy(0.48, seed=2)],
                   forecaster=[_noisy(2.0, seed=3)])
    rows = {t.target: t for t in targets(res)}
    assert rows["learned_game ade <= 1.25 x inverse_game's"].verdict == verdict
    # The strongest non-oracle baseline is the forecaster (the inverse game is excluded),
    # also beside the goal-conditioned track, which is told the goals (a regression: the
    # 5-seed study's targets table compared the learned game with it).
    assert strongest_baseline(res, exclude=("learned_game", "inverse_game")) == "forecaster"
    res.merge(_results(learned_game_goals=[_noisy(0.1, seed=4)]))
    assert strongest_baseline(res, exclude=("learned_game", "inverse_game")) == "forecaster"
    assert "learned_game ade <= 0.8 x forecaster's" in {t.target for t in targets(res)}


def test_comparisons_give_a_paired_verdict() -> None:
    res = _results(learned_game=[_noisy(0.4, seed=1)], inverse_game=[_noisy(0.45, seed=2)],
                   forecaster=[_noisy(0.4, seed=1)])
    rows = {r["against"]: r for r in comparisons(res)}
    assert rows["forecaster"]["verdict"] == "undecided"  # the same values
    assert rows["inverse_game"]["verdict"] == "better"
    assert rows["inverse_game (ceiling)"]["measure"] == "ADE ratio"


def test_ablations_train_at_a_matched_budget() -> None:
    from madg.learn.presets import preset

    base = preset("default")
    from dataclasses import replace

    base = replace(base, epochs=8, patience=8)
    control, n = ablation_config(base, ABLATIONS["all_terms"][1], 400)
    assert n is None and control == base
    small, n = ablation_config(base, ABLATIONS["episodes_100"][1], 400)
    # same gradient steps, validated at the same ones
    assert n == 100 and (small.epochs, small.patience, small.val_every) == (32, 32, 4)
    big, _ = ablation_config(base, ABLATIONS["episodes_2000"][1], 400)
    assert big.epochs == 2 and big.val_every == 1
    no_cost, _ = ablation_config(base, ABLATIONS["no_cost"][1], 400)
    assert no_cost.loss.ece == 0 and no_cost.loss.entropy == 0 and no_cost.epochs == 8


def test_full_study_runs_everything_and_the_default_is_smaller() -> None:
    default = StudySettings()
    assert default.seeds == 2 and "all_terms" in default.ablations
    assert {"learned_game", "inverse_game", "forecaster"} <= set(default.baselines)
    full = StudySettings(full=True).resolved()
    assert full.seeds == 5 and full.ablations == ALL_ABLATIONS and full.baselines == BASELINES
    assert (full.inverse_starts, full.inverse_steps) == (4, 40)


def test_settings_of_the_wrong_type_and_unknown_methods_are_one_line_errors() -> None:
    with pytest.raises(InvalidValueError, match="episodes"):
        StudySettings(episodes="many")  # type: ignore[arg-type]
    with pytest.raises(InvalidValueError, match="device"):
        StudySettings(device="bogus")
    from madg.evaluate.study.methods import fit_method

    with pytest.raises(InvalidValueError, match="learned_game"):
        fit_method("bogus", None, 10)  # type: ignore[arg-type]


@pytest.mark.slow
def test_full_baseline_job_adds_the_k_curve_and_the_shift_tests() -> None:
    from madg.data.generate import generate
    from madg.evaluate.study import RunKey
    from madg.evaluate.study.experiments import baseline_job
    from madg.evaluate.study.settings import generate_settings
    from madg.evaluate.study.shifts import SHIFTS, shift_data

    s = StudySettings(quick=True, full=True).resolved()
    assert s.full and s.seeds == 1  # quick shrinks the full study
    wide = shift_data(s, "wide_angles")
    assert wide.settings["spec"]["config"]["crossing_angle"] == [120.0, 170.0]
    assert shift_data(s, "crossing_3").num_agents == 3
    res = baseline_job(generate(generate_settings(s)), s, RunKey("constant_velocity"))
    curve = res.curves["constant_velocity"]["k_curve"]
    assert [int(r[0]) for r in curve] == [5, 10]  # quick: the first two k
    assert all(r[2] <= r[1] <= r[3] for r in curve)  # ADE inside its band
    for name in SHIFTS:
        assert res.summary(f"shift:{name}", "ade:constant_velocity")[0] > 0
    assert len(res.episodes["constant_velocity"]["ade"][0]) > 0


def test_pooled_seed_spread_is_over_seeds_not_data_sets() -> None:
    """Two data sets of different difficulty, two seeds that agree on each: the pooled
    seed spread is zero (it was the spread of four per-run means, mixing data sets)."""
    from madg.evaluate.study.intervals import fmt_spread
    from madg.evaluate.study.results import Results
    from madg.evaluate.study.run import pool_data_seeds

    parts = []
    for level in (0.2, 0.6):
        r = Results()
        for _ in range(2):
            r.add("m", "ade", level)
            r.add_episodes("m", "ade", [level] * 5)
        parts.append(r)
    pooled = pool_data_seeds(parts)
    assert fmt_spread(pooled, "m", "ade") == "± 0.000 (n=2)"
    assert fmt_spread(parts[0], "m", "ade") == "± 0.000 (n=2)"
