"""Agent dynamics against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from madg.game import DoubleIntegrator, Dynamics, LinearDynamics, Unicycle

F64 = torch.float64


def test_double_integrator_hand_values():
    f = DoubleIntegrator(dt=0.1)
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=F64)
    u = torch.tensor([[0.5, -1.0]], dtype=F64)
    # p+ = p + v dt, v+ = v + a dt
    expected = torch.tensor([[1.3, 2.4, 3.05, 3.9]], dtype=F64)
    torch.testing.assert_close(f(x, u), expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(f.velocity(x), x[:, 2:4])
    assert (f.state_dim, f.control_dim, f.position_indices) == (4, 2, (0, 1))


def test_unicycle_hand_values():
    f = Unicycle(dt=0.1)
    th = math.pi / 6
    x = torch.tensor([[1.0, 2.0, 2.0, th]], dtype=F64)
    u = torch.tensor([[1.0, 0.5]], dtype=F64)
    # x+ = x + v cos(theta) dt, y+ = y + v sin(theta) dt, v+ = v + a dt, theta+ = theta + w dt
    expected = torch.tensor(
        [[1.0 + 2.0 * math.cos(th) * 0.1, 2.0 + 2.0 * 0.5 * 0.1, 2.1, th + 0.05]], dtype=F64
    )
    torch.testing.assert_close(f(x, u), expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(
        f.velocity(x), torch.tensor([[2.0 * math.cos(th), 1.0]], dtype=F64), rtol=0, atol=1e-15
    )
    assert (f.state_dim, f.control_dim, f.position_indices) == (4, 2, (0, 1))


def test_unicycle_heading_north_moves_along_y():
    f = Unicycle(dt=0.5)
    x = torch.tensor([[0.0, -4.0, 1.33, math.pi / 2]], dtype=F64)
    nxt = f(x, torch.zeros(1, 2, dtype=F64))
    torch.testing.assert_close(
        nxt, torch.tensor([[0.0, -4.0 + 0.665, 1.33, math.pi / 2]], dtype=F64), rtol=0, atol=1e-15
    )


def test_linear_dynamics_and_batch_shapes():
    A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=F64)
    B = torch.tensor([[0.0], [0.1]], dtype=F64)
    f = LinearDynamics(A, B)
    assert (f.state_dim, f.control_dim) == (2, 1)
    x = torch.randn(5, 2, dtype=F64)
    u = torch.randn(5, 1, dtype=F64)
    torch.testing.assert_close(f(x, u), (A @ x.T + B @ u.T).T)
    # Leading dimensions beyond the batch are kept, for every model.
    for g, (nx, nu) in ((f, (2, 1)), (DoubleIntegrator(), (4, 2)), (Unicycle(), (4, 2))):
        out = g(torch.randn(3, 4, nx, dtype=F64), torch.randn(3, 4, nu, dtype=F64))
        assert out.shape == (3, 4, nx) and out.dtype == F64


def test_models_satisfy_the_protocol():
    for f in (DoubleIntegrator(), Unicycle(), LinearDynamics(torch.eye(2), torch.eye(2))):
        assert isinstance(f, Dynamics)


@pytest.mark.parametrize(
    "model",
    [
        DoubleIntegrator(0.1),
        Unicycle(0.2),
        LinearDynamics(torch.randn(3, 3, dtype=F64), torch.randn(3, 2, dtype=F64)),
    ],
    ids=["double_integrator", "unicycle", "linear"],
)
def test_closed_form_jacobians_match_autograd(model):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, model.state_dim, generator=gen, dtype=torch.float64)
    u = torch.randn(6, model.control_dim, generator=gen, dtype=torch.float64)
    A, B = model.jacobians(x, u)
    for s in range(6):
        Ja, Jb = torch.autograd.functional.jacobian(model, (x[s : s + 1], u[s : s + 1]))
        torch.testing.assert_close(A[s], Ja[0, :, 0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(B[s], Jb[0, :, 0], rtol=1e-12, atol=1e-12)
