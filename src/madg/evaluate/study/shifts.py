"""Shift tests of ``madg run --full``: methods fitted on the study's crossing data,
evaluated (all episodes, k as the study's) on data sets of unseen geometries: wider
crossing angles, faster starts, 3-agent crossings, the circle with 4 agents."""

from __future__ import annotations

from typing import Any

from madg.errors import MadgError
from madg.evaluate.study.results import Results
from madg.evaluate.study.settings import StudySettings, generate_settings

#: name -> (description, generation overrides). Options are the scenario's config.
SHIFTS: dict[str, tuple[str, dict[str, Any]]] = {
    "wide_angles": ("crossing angles 120-170 degrees (trained on 60-120)",
                    {"options": '{"crossing_angle": [120.0, 170.0]}'}),
    "fast_starts": ("initial speeds 0.5-1.5 m/s (trained on 0-0.5)",
                    {"options": '{"initial_speed": [0.5, 1.5]}'}),
    "crossing_3": ("3-agent crossings", {"agents": 3}),
    "circle_4": ("the circle scenario with 4 agents", {"scenario": "circle", "agents": 4}),
}

#: Methods whose one fitted predictor is evaluated on the shifted data (the oracle is
#: rebuilt on each: its game is the data's).
SHIFT_METHODS = ("constant_velocity", "cv_least_squares", "recurrent_bc", "forecaster",
                 "learned_game", "oracle")


def shift_data(s: StudySettings, name: str) -> Any:
    """The shifted data set ``name`` (100 episodes, quick: 10; its own seed)."""
    from madg.data.generate import generate

    ov = dict(SHIFTS[name][1])
    return generate(generate_settings(s, episodes=10 if s.quick else 100,
                                      seed=s.seed + 200_003, **ov))


def shift_tests(predictor: Any, name: str, s: StudySettings, res: Results) -> None:
    """Evaluate ``predictor`` (method ``name``) on every shifted data set; a method that
    cannot predict one (e.g. a fixed agent count) is noted "n/a" with the reason."""
    from madg.evaluate.baselines import Oracle
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor

    for shift in SHIFTS:
        data = shift_data(s, shift)
        try:
            p = Oracle(data) if name == "oracle" else predictor
            ev = evaluate_predictor(p, data, EvaluationSettings(observed=s.observed,
                                                                split="all"))
        except (MadgError, RuntimeError, ValueError, IndexError) as e:
            res.notes.append(f"shift {shift}: {name} n/a ({str(e).splitlines()[0][:120]})")
            continue
        res.add(f"shift:{shift}", f"ade:{name}", ev.ade)
        res.add(f"shift:{shift}", f"fde:{name}", ev.fde)
        if ev.goal_reach_rate is not None:
            res.add(f"shift:{shift}", f"goal_reach:{name}", ev.goal_reach_rate)
