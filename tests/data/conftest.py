"""Small data sets shared by the data tests (generated once per session: generation is the
slow part)."""

from __future__ import annotations

import pytest

from madg.data import Dataset, GenerateSettings, generate

# Short horizons keep the tests fast where the property does not need the full 6 s.
SMALL = GenerateSettings(scenario="crossing", episodes=9, horizon=20, seed=3)


@pytest.fixture(scope="session")
def small_settings() -> GenerateSettings:
    """The settings of :func:`small_crossing`."""
    return SMALL


@pytest.fixture(scope="session")
def small_crossing() -> Dataset:
    """9 crossing episodes of 20 steps, seed 3."""
    return generate(SMALL)


@pytest.fixture(scope="session")
def crossing_full() -> Dataset:
    """20 crossing episodes of the full 60 steps, seed 0 (the statistics tests)."""
    return generate(GenerateSettings(scenario="crossing", episodes=20, seed=0))


@pytest.fixture(scope="session")
def maxent_short() -> Dataset:
    """4 maxent-madg episodes of 6 receding-horizon steps (format round trips)."""
    return generate(GenerateSettings(scenario="maxent-madg", episodes=4, horizon=6, seed=1))
