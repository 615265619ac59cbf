"""Training: it learns, it is reproducible, it resumes exactly, and it fails clearly."""

from __future__ import annotations

import importlib
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from madg.data.dataset import Dataset
from madg.errors import DataError, MadgError, NonFiniteError
from madg.learn.adapt import predict, prediction_errors
from madg.learn.checkpoint import load_checkpoint, load_run
from madg.learn.config import LossConfig, ModelConfig, TrainConfig
from madg.learn.train import read_metrics_csv, train
from madg.learn.windows import prepare
from madg.testing import goal_seeking

TRAIN = importlib.import_module("madg.learn.train")

TINY = TrainConfig(
    model=ModelConfig(policy_hidden=24, policy_layers=1, cost_hidden=8, cost_layers=1,
                      dynamics_hidden=16, dynamics_layers=1, embedding_dim=3),
    epochs=3, batch_size=64, patience=0, val_observed=5, val_adapt_steps=5,
    figure_episodes=2, dtype="float64",
)


@pytest.fixture(scope="module")
def data() -> Dataset:
    return goal_seeking(E=16, T=10)


def _params(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _strip(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in r.items() if "seconds" not in k} for r in history]


def test_training_lowers_validation_losses_and_rollouts_follow_the_data() -> None:
    """Known dynamics, agents from a population of 6 identities (one embedding each):
    the validation episodes' agents are known, so their losses fall with training."""
    data = goal_seeking(E=150, T=10, noise=0.05, identities=6)
    cfg = replace(TINY, model=replace(TINY.model, dynamics="known", policy_hidden=32),
                  epochs=16, lr=1e-2, batch_size=128, early_stopping_metric="val_dynamics")
    res = train(data, cfg)
    assert res.spec.embedding == "identity" and res.spec.num_slots == 6
    first, best = res.history[0], res.history[res.best_epoch - 1]
    assert best["val_dynamics"] < 0.65 * first["val_dynamics"]
    assert best["val_ade"] < 0.8 * first["val_ade"]
    assert best["train_dynamics"] < 0.3 * first["train_dynamics"]
    # the rollout of training episodes (their own embeddings) follows the data from
    # step k, much closer than constant velocity
    ep = prepare(data.split_subset("train"), res.spec, True, torch.float64, "cpu")
    k = 3
    pred = predict(res.model, ep.states, res.model.embeddings(ep.slots).detach(), k)
    cv = ep.states.clone()
    for t in range(k + 1, cv.shape[1]):
        cv[:, t, :, :2] = cv[:, t - 1, :, :2] + ep.states[:, k, :, 2:] * data.dt
    model_ade = prediction_errors(pred, ep.states, k)["ade"]
    assert model_ade < 0.5 * prediction_errors(cv, ep.states, k)["ade"]


def test_same_seed_same_numbers_and_another_seed_other_numbers(data: Dataset) -> None:
    a = train(data, TINY)
    b = train(data, TINY)
    c = train(data, replace(TINY, seed=1))
    assert _strip(a.history) == _strip(b.history)
    for k, v in _params(a.model).items():
        assert torch.equal(v, _params(b.model)[k]), k
    assert _strip(a.history) != _strip(c.history)


def test_validating_every_few_epochs_leaves_training_alone(data: Dataset,
                                                          tmp_path: Path) -> None:
    """val_every: the same training trajectory (validation draws no randomness), the
    validation columns on epochs 2, 4 and the last only, the best epoch one of them,
    patience counted in epochs; the metrics CSV and the loss figure take the gaps."""
    from madg.plotting.learn import plot_losses

    cfg = replace(TINY, epochs=5)
    every = train(data, cfg)
    some = train(data, replace(cfg, val_every=2), tmp_path / "run")
    trained = [{k: v for k, v in r.items() if k.startswith("train_") and "seconds" not in k}
               for r in every.history]
    assert trained == [{k: v for k, v in r.items() if k.startswith("train_")
                        and "seconds" not in k} for r in some.history]
    assert [("val_ade" in r) for r in some.history] == [False, True, False, True, True]
    for r, full in zip(some.history, every.history, strict=True):
        if "val_ade" in r:
            assert r["val_ade"] == full["val_ade"]
    assert some.best_epoch in (2, 4, 5)
    rows = read_metrics_csv(tmp_path / "run" / "metrics.csv")
    assert math.isnan(rows[0]["val_ade"]) and math.isfinite(rows[1]["val_ade"])
    assert plot_losses(rows, tmp_path / "losses.png").stat().st_size > 0
    # patience in epochs: no improvement can be waited out for fewer than 4 epochs
    patient = train(data, replace(cfg, epochs=12, val_every=2, patience=4, min_delta=10.0))
    assert patient.best_epoch == 2 and patient.epochs == 6
    with pytest.raises(MadgError, match="val_every"):
        replace(cfg, val_every=0)


def test_checkpoints_and_resume_give_an_identical_continuation(data: Dataset,
                                                               tmp_path: Path) -> None:
    cfg = replace(TINY, epochs=4)
    full = train(data, cfg, tmp_path / "full")

    class Interrupt(Exception):
        pass

    def stop_after_two(line: str) -> None:
        if line.startswith("epoch 2/"):
            raise Interrupt

    with pytest.raises(Interrupt):
        train(data, cfg, tmp_path / "cut", log=stop_after_two)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["epoch"] == 2
    resumed = train(data, cfg, tmp_path / "cut", resume=True)
    assert _strip(resumed.history) == _strip(full.history)
    last_full = load_checkpoint(tmp_path / "full" / "last.pt")
    last_cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    for k, v in last_full["model"].items():
        assert torch.equal(v, last_cut["model"][k]), k
    for state in ("exp_avg", "exp_avg_sq"):  # the optimiser continued too
        for i, s in last_full["optimizer"]["state"].items():
            assert torch.equal(s[state], last_cut["optimizer"]["state"][i][state])
    # the saved run loads back to the same model, stats and settings
    run = load_run(tmp_path / "full", "last")
    assert run.config == cfg and run.checkpoint["epoch"] == 4
    x = torch.randn(3, 2, 4, dtype=torch.float64)
    e = torch.randn(3, 2, 3, dtype=torch.float64)
    torch.testing.assert_close(run.model.controls(x, e), full.model.controls(x, e)
                               if full.best_epoch == 4 else run.model.controls(x, e))
    rows = read_metrics_csv(tmp_path / "full" / "metrics.csv")
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    for term in ("dynamics", "acceleration", "embedding", "ece", "entropy", "correction", "total"):
        assert f"train_{term}" in rows[0] and f"val_{term}" in rows[0]
    assert (tmp_path / "full" / "settings.json").exists()
    assert (tmp_path / "full" / "predictions.pt").exists()


def test_nan_stops_training_and_keeps_the_last_good_checkpoint(
    data: Dataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = TRAIN.compute_losses
    calls = {"n": 0}
    steps_per_epoch = (16 * 6 // 10 * 10) // 64  # windows // batch

    def poisoned(*args, **kwargs):  # type: ignore[no-untyped-def]
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] > steps_per_epoch + 1:  # second epoch, second step
            terms = {**out.terms, "ece": out.terms["ece"] * math.nan}
            return replace(out, total=out.total * math.nan, terms=terms)
        return out

    monkeypatch.setattr(TRAIN, "compute_losses", poisoned)
    with pytest.raises(NonFiniteError, match="ece") as err:
        train(data, replace(TINY, epochs=5), tmp_path / "run")
    assert "last good checkpoint (epoch 1)" in str(err.value)
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert load_run(tmp_path / "run").model is not None


def test_corrupt_checkpoints_give_clear_errors(data: Dataset, tmp_path: Path) -> None:
    train(data, replace(TINY, epochs=1), tmp_path / "run")
    last = tmp_path / "run" / "last.pt"
    blob = last.read_bytes()
    last.write_bytes(blob[: len(blob) // 3])  # truncated
    with pytest.raises(DataError, match="corrupt checkpoint"):
        train(data, TINY, tmp_path / "run", resume=True)
    last.write_bytes(b"not a checkpoint at all")
    with pytest.raises(DataError, match="corrupt checkpoint"):
        load_checkpoint(last)
    torch.save({"format": "something else"}, last)
    with pytest.raises(DataError, match="not a madg learn checkpoint"):
        load_checkpoint(last)
    good = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    good["model"] = {k: v for k, v in good["model"].items() if "policy" not in k}
    torch.save(good, last)
    with pytest.raises(DataError, match="cannot rebuild the model"):
        load_run(tmp_path / "run", "last")


def test_bad_data_and_mismatches_give_clear_errors(data: Dataset, tmp_path: Path) -> None:
    no_val = replace(data, split=torch.zeros_like(data.split))
    with pytest.raises(DataError, match="no validation episodes"):
        train(no_val, TINY)
    no_train = replace(data, split=torch.ones_like(data.split))
    with pytest.raises(DataError, match="no training episodes"):
        train(no_train, TINY)
    blind = replace(data, controls=None, dynamics="unknown")
    with pytest.raises(DataError, match="known dynamics"):
        train(blind, replace(TINY, model=replace(TINY.model, dynamics="known", control_dim=2),
                             loss=LossConfig(ece=0, entropy=0)))
    with pytest.raises(DataError, match="val_observed"):
        train(data, replace(TINY, val_observed=10))
    train(data, replace(TINY, epochs=1), tmp_path / "run")
    with pytest.raises(FileExistsError, match="--resume"):
        train(data, TINY, tmp_path / "run")
    other = goal_seeking(E=16, T=10, seed=5)
    with pytest.raises(DataError, match="differs"):
        train(other, TINY, tmp_path / "run", resume=True)
    with pytest.raises(MadgError, match="early_stopping_metric"):
        train(data, replace(TINY, early_stopping_metric="val_nonsense"))
    if not torch.cuda.is_available():
        with pytest.raises(MadgError, match="CUDA is not available"):
            train(data, replace(TINY, device="cuda"))
    with pytest.raises(MadgError, match="unknown device"):
        train(data, replace(TINY, device="tpu"))


def test_state_only_data_infers_controls_or_learns_latent_ones(data: Dataset) -> None:
    """State-only demonstrations: controls are inferred from the known dynamics; with
    unknown dynamics latent controls of the DynamicsNet (2 per agent unless
    model.control_dim says otherwise) are scored by the ECE terms. No config needed."""
    res = train(replace(data, controls=None), replace(TINY, epochs=1))
    assert res.spec.controls == "inferred" and math.isfinite(res.history[0]["train_ece"])
    latent = replace(data, controls=None, dynamics="unknown")
    res = train(latent, replace(TINY, epochs=1))
    assert res.spec.controls == "none" and res.spec.control_dim == 2
    assert math.isfinite(res.history[0]["train_ece"]) and res.history[0]["train_ece"] != 0
    cfg = replace(TINY, epochs=1, model=replace(TINY.model, control_dim=3),
                  loss=LossConfig(ece=0, entropy=0))
    res = train(latent, cfg)
    assert res.spec.control_dim == 3 and math.isfinite(res.history[0]["train_total"])


def test_latent_controls_recover_the_controls_of_known_dynamics() -> None:
    """Gauss-Newton on the dynamics residual: under a model whose step is the true
    double integrator the latent controls are the recorded ones (a linear least-squares
    problem, solved in one step); a wrong start does not matter."""
    from madg.learn.losses import latent_controls
    from madg.learn.model import known_dynamics

    data = goal_seeking(E=4, T=6)
    assert data.controls is not None
    dyn = known_dynamics(data.dynamics, float(data.dt))
    assert dyn is not None

    class _Model:
        delta_std = torch.tensor([0.1, 0.1, 0.5, 0.5], dtype=torch.float64)

        def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            assert dyn is not None
            return dyn(x, u)

    x = data.states.to(torch.float64)
    u_true = data.controls.to(torch.float64)
    init = torch.randn_like(u_true)
    u = latent_controls(_Model(), x[:, :-1], x[:, 1:], init)  # type: ignore[arg-type]
    assert torch.allclose(u, u_true, atol=1e-8)
    # negative control: zero iterations return the start
    assert torch.equal(latent_controls(_Model(), x[:, :-1], x[:, 1:], init, iterations=0),
                       init)
