"""The generation spec stored with a data set, read back, and the game its scenario
rebuilds from it; old files without a spec parse to the same spec."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from madg.data import io
from madg.data.generate import GenerateSettings, generate
from madg.data.scenarios import CrossingConfig, data_game
from madg.data.spec import SPEC_KEY, GenerationSpec, generation_spec, legacy_spec
from madg.errors import DataError


@pytest.fixture(scope="module")
def crossing():
    return generate(GenerateSettings(scenario="crossing", episodes=4, horizon=12, seed=2,
                                     split=(0.5, 0.25, 0.25)))


def test_the_spec_is_written_at_generation_and_read_back_from_the_file(crossing, tmp_path):
    spec = crossing.generation
    assert isinstance(spec, GenerationSpec) and isinstance(spec.config, CrossingConfig)
    assert (spec.scenario, spec.mode, spec.window, spec.sampling) == ("crossing", "full", None,
                                                                     "ece")
    assert spec.config.horizon == 12 and spec.control_effort == pytest.approx(0.4)
    path = io.save(crossing, tmp_path / "c.h5")
    assert io.load(path).generation == spec
    assert GenerationSpec.from_json(spec.as_json()) == spec


def test_old_files_without_a_spec_parse_to_the_same_spec(crossing):
    old = replace(crossing, settings={k: v for k, v in crossing.settings.items()
                                      if k != SPEC_KEY})
    assert SPEC_KEY in crossing.settings and SPEC_KEY not in old.settings
    assert legacy_spec(old) == crossing.generation
    mm = generate(GenerateSettings(scenario="maxent-madg", episodes=2, horizon=4, seed=0))
    mm_old = replace(mm, settings={k: v for k, v in mm.settings.items() if k != SPEC_KEY})
    assert legacy_spec(mm_old) == mm.generation
    assert mm.generation.window == 10 and mm.generation.noise() == (1.0, 1.0)
    # Games from either spec are the same.
    for new, old_ in ((crossing, old), (mm, mm_old)):
        a, b = data_game(new), data_game(old_)
        for pa, pb in zip(a.params, b.params, strict=True):
            for k in pa:
                torch.testing.assert_close(pa[k], pb[k], rtol=0, atol=0)


def test_data_of_no_known_scenario_have_no_spec_and_no_game(crossing):
    imported = replace(crossing, scenario="imported", settings={"radius": 0.3})
    assert generation_spec(imported) is None
    with pytest.raises(DataError, match="no game is known"):
        data_game(imported)
    with pytest.raises(DataError, match="incomplete"):
        GenerationSpec.from_json({"scenario": "crossing"})
    with pytest.raises(DataError):
        replace(crossing.generation, mode="full", window=10)


def test_the_scenario_rebuilds_the_generating_game(crossing):
    game = data_game(crossing, torch.tensor([1, 3]), horizon=5)
    assert game.horizon == 5 and game.num_agents == 2
    torch.testing.assert_close(game.params[0]["goal"], crossing.params["goal"][[1, 3], 0])
    w = game.params[1]["weights"]
    torch.testing.assert_close(w[:, :3], crossing.params["weights"][[1, 3], 1])
    assert bool((w[:, 3] == crossing.generation.control_effort).all())
