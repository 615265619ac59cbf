"""The learned dynamics' unit control response (issue 12, unknown dynamics) and the
device-generic training path (CPU here; the same code runs on CUDA)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tests.gamecost.test_game_train import _data

from madg.learn.game_train import GameTrainSettings, LearnedDynamics, train_game_cost
from madg.learn.networks import DynamicsNet


def test_control_affine_dynamics_net_has_unit_control_columns_whatever_the_weights() -> None:
    torch.manual_seed(0)
    net = DynamicsNet(4, 2, 16, 2, "silu", layer_norm=False, residual=True,
                      control_affine=True).double()
    with torch.no_grad():  # scale the gain network: the columns stay of unit norm
        for p in net.gain.parameters():
            p.mul_(37.0)
        net.gain0.mul_(1e-3)
    x = torch.randn(5, 4, dtype=torch.float64)
    u = torch.randn(5, 2, dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda uu: net(x, uu).sum(0), u)  # (4, 5, 2)
    J = jac.permute(1, 0, 2)  # (5, 4, 2): d out_s / d u_s
    assert torch.allclose(J.norm(dim=1), torch.ones(5, 2, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(J, net.control_matrix(x), atol=1e-12)
    # affine in u: the output at u is f(x) + G(x) u exactly
    zero = net(x, torch.zeros_like(u))
    assert torch.allclose(net(x, u), zero + (J @ u.unsqueeze(-1)).squeeze(-1), atol=1e-12)
    # negative control: the unconstrained network's control response has no fixed scale
    free = DynamicsNet(4, 2, 16, 2, "silu", layer_norm=False, residual=True).double()
    Jf = torch.autograd.functional.jacobian(lambda uu: free(x, uu).sum(0), u).permute(1, 0, 2)
    assert not torch.allclose(Jf.norm(dim=1), torch.ones(5, 2, dtype=torch.float64), atol=0.1)


def test_learned_dynamics_jacobians_match_finite_differences_with_unit_response() -> None:
    torch.manual_seed(1)
    ld = LearnedDynamics(4, 2, 0.1, hidden=16, control_affine=True).double()
    states = torch.randn(6, 7, 2, 4, dtype=torch.float64)
    ld.fit_normalisation(states)
    x = torch.randn(3, 4, dtype=torch.float64)
    u = torch.randn(3, 2, dtype=torch.float64)
    A, B = ld.jacobians(x, u)
    h = 1e-6
    for j in range(2):
        du = torch.zeros_like(u)
        du[:, j] = h
        fd = (ld(x, u + du) - ld(x, u - du)) / (2 * h)
        assert torch.allclose(B[..., j], fd, atol=1e-7)
    for j in range(4):
        dx = torch.zeros_like(x)
        dx[:, j] = h
        fd = (ld(x + dx, u) - ld(x - dx, u)) / (2 * h)
        assert torch.allclose(A[..., j], fd, atol=1e-6)
    # the response of a unit control, in step-std units, has norm 1
    assert torch.allclose((B / ld.dx_std[:, None]).norm(dim=1),
                          torch.ones(3, 2, dtype=torch.float64), atol=1e-10)


def test_latent_controls_train_with_unit_scale_and_old_networks_stay_loadable(
        tmp_path: Path) -> None:
    from madg.learn.game_checkpoint import load_game_model, save_game_model

    data = _data(controls=False, dynamics="unknown")
    s = GameTrainSettings(epochs=2, batch_size=3, hidden=16, embedding_dim=4)
    model = train_game_cost(data, s)
    assert isinstance(model.dynamics, LearnedDynamics) and model.dynamics.control_affine
    std = model.cost.control_std  # latent controls in unit scale, not the 1e-3 placeholder
    assert torch.allclose(std, torch.ones_like(std))
    assert all(torch.isfinite(torch.tensor([h.nll, h.dynamics])).all() for h in model.history)
    save_game_model(model, tmp_path / "m.pt")
    back = load_game_model(tmp_path / "m.pt")
    assert isinstance(back.dynamics, LearnedDynamics) and back.dynamics.control_affine
    x = torch.randn(4, 4)
    u = torch.randn(4, 2)
    assert torch.allclose(back.dynamics(x, u), model.dynamics(x, u))
    old = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=3, hidden=16,
                                                  embedding_dim=4, dynamics_affine=False))
    assert not old.dynamics.control_affine  # type: ignore[attr-defined]
    save_game_model(old, tmp_path / "old.pt")
    assert not load_game_model(tmp_path / "old.pt").dynamics.control_affine  # type: ignore


def test_training_on_an_explicit_cpu_device_gives_the_default_numbers() -> None:
    data = _data()
    s = GameTrainSettings(epochs=2, batch_size=3, hidden=16, embedding_dim=4)
    a = train_game_cost(data, s)
    b = train_game_cost(data, s, device=torch.device("cpu"))
    assert [h.nll for h in a.history] == [h.nll for h in b.history]
    assert a.device == torch.device("cpu")


def test_train_game_accepts_devices_and_refuses_absent_ones(tmp_path: Path, capsys) -> None:
    from madg.cli.main import main
    from madg.data.io import save

    path = tmp_path / "d.h5"
    save(_data(), path)
    assert main(["train-game", str(path), "--out", str(tmp_path / "r"), "--epochs", "1",
                 "--hidden", "8", "--embedding-dim", "4", "--no-encoder", "--no-progress",
                 "--device", "cpu"]) == 0
    capsys.readouterr()
    bad = ["train-game", str(path), "--out", str(tmp_path / "r2"), "--epochs", "1"]
    if not torch.cuda.is_available():
        assert main([*bad, "--device", "cuda"]) == 1
        assert "CUDA is not available" in capsys.readouterr().err
    assert main([*bad, "--device", "bogus"]) == 1
    assert "not a torch device" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()  # refused before anything is written


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_training_and_prediction_run_on_cuda() -> None:
    from madg.evaluate.protocol import EvaluationSettings, evaluate_predictor
    from madg.learn.game_encoder import EncoderSettings, train_embedding_encoder
    from madg.learn.game_predictor import GamePredictor

    data = _data(E=10)
    model = train_game_cost(data, GameTrainSettings(epochs=1, batch_size=3, hidden=8,
                                                    embedding_dim=4), device="cuda")
    assert model.device.type == "cuda" and model.embeddings.is_cuda
    model.encoder = train_embedding_encoder(model, data, EncoderSettings(
        epochs=2, likelihood_epochs=1, min_observed=2, max_observed=4)).encoder
    ev = evaluate_predictor(GamePredictor(model), data, EvaluationSettings(observed=4))
    assert ev.predicted.device.type == "cpu" and torch.isfinite(ev.predicted).all()
