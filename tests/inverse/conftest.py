"""The inverse-game tests' shared set-up: a small generated crossing data set per test
module (40 episodes; the module's ``CROSSING_SEED``, default 3), saved beside it."""

from __future__ import annotations

from pathlib import Path

import pytest

from madg.data.dataset import Dataset
from madg.data.generate import GenerateSettings, generate
from madg.data.io import save


@pytest.fixture(scope="module")
def crossing(request, tmp_path_factory) -> tuple[Dataset, Path]:
    seed = int(getattr(request.module, "CROSSING_SEED", 3))
    out = tmp_path_factory.mktemp(f"crossing{seed}") / "crossing.h5"
    data = generate(GenerateSettings(scenario="crossing", episodes=40, seed=seed))
    save(data, out)
    return data, out
