"""Fixtures of the learning tests; the data builders live in :mod:`madg.testing`."""

from __future__ import annotations

import pytest

from madg.testing import goal_seeking


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory):
    """One small trained run shared by the adaptation, solver and figure tests:
    (data, TrainResult, run_dir). Goal-seeking agents with per-episode embeddings,
    known dynamics; the val and test agents are new to the model."""
    from madg.learn.config import ModelConfig, TrainConfig
    from madg.learn.train import train

    data = goal_seeking(E=100, T=16, noise=0.1, seed=3)
    cfg = TrainConfig(
        model=ModelConfig(policy_hidden=48, policy_layers=2, cost_hidden=16, cost_layers=1,
                          dynamics="known", embedding_dim=4),
        epochs=40, batch_size=128, lr=5e-3, patience=0, val_observed=6,
        val_adapt_steps=10, figure_episodes=3, dtype="float64",
        early_stopping_metric="train_total",
    )
    run_dir = tmp_path_factory.mktemp("learn") / "run"
    return data, train(data, cfg, run_dir), run_dir
