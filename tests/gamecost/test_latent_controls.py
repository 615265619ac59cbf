"""Latent controls of state-only data under learned dynamics: the control-affine
DynamicsNet's orthonormal basis (its controls are a closed-form function of the
network), the Gauss-Newton controls of the unconstrained network, and the warm-up that
makes them consistent with the transitions before the cost joins."""

from __future__ import annotations

import pytest
import torch

from madg.game.dynamics import dynamics_by_name
from madg.learn.game_dynamics import LearnedDynamics, fit_dynamics
from madg.learn.networks import DynamicsNet


def test_orthonormal_basis_has_orthonormal_columns_a_projected_drift_and_exact_controls(
) -> None:
    torch.manual_seed(0)
    net = DynamicsNet(5, 2, 16, 2, "silu", layer_norm=False, residual=True,
                      control_affine=True).double()
    x, u = torch.randn(50, 5, dtype=torch.float64), torch.randn(50, 2, dtype=torch.float64)
    with torch.no_grad():
        f, G = net.drift_and_gain(x)
    eye = torch.eye(2, dtype=torch.float64).expand(50, 2, 2)
    assert torch.allclose(G.transpose(-1, -2) @ G, eye, atol=1e-12)
    assert float((G.transpose(-1, -2) @ f.unsqueeze(-1)).abs().max()) < 1e-12  # drift off G
    with torch.no_grad():
        y = net(x, u)
    assert torch.allclose(net.controls_of(x, y), u, atol=1e-10)  # the step's own control
    # negative control: the unit basis leaves the drift free, so G'y is not the control
    # (its least-squares solve still is)
    unit = DynamicsNet(5, 2, 16, 2, "silu", layer_norm=False, residual=True,
                       control_affine=True, control_basis="unit").double()
    unit.load_state_dict(net.state_dict())
    yu = unit(x, u)
    fu, Gu = unit.drift_and_gain(x)
    assert not torch.allclose((Gu.transpose(-1, -2) @ yu.unsqueeze(-1)).squeeze(-1), u,
                              atol=1e-3)
    assert torch.allclose(unit.controls_of(x, yu), u, atol=1e-6)


@pytest.mark.parametrize("affine", [True, False])
def test_latent_controls_reproduce_the_networks_own_steps(affine: bool) -> None:
    torch.manual_seed(1)
    ld = LearnedDynamics(4, 2, 0.1, hidden=16, control_affine=affine).double()
    x = torch.randn(3, 7, 2, 4, dtype=torch.float64)
    u = 0.5 * torch.randn(3, 7, 2, 2, dtype=torch.float64)
    with torch.no_grad():
        y = ld(x, u)
    with torch.no_grad():
        got = ld.latent_controls(x, y)
    assert got.shape == u.shape
    assert float((got - u).abs().max()) < (1e-9 if affine else 1e-3)  # closed form; 20 GN steps


def _unicycles(E: int = 24, T: int = 30, N: int = 2, seed: int = 0) -> tuple[torch.Tensor,
                                                                              torch.Tensor]:
    """(E, T+1, N, 4) unicycle states driven by random smooth controls, and the controls."""
    g = torch.Generator().manual_seed(seed)
    dyn = dynamics_by_name("unicycle", 0.1)
    x = torch.cat([4 * torch.rand(E, N, 2, generator=g) - 2,
                   6.28 * torch.rand(E, N, 1, generator=g) - 3.14,
                   0.5 + torch.rand(E, N, 1, generator=g)], dim=-1).double()
    u = torch.randn(E, T, N, 2, generator=g, dtype=torch.float64)
    xs = [x]
    for t in range(T):
        xs.append(dyn(xs[-1].reshape(-1, 4), u[:, t].reshape(-1, 2)).reshape(E, N, 4))
    return torch.stack(xs, dim=1).float(), u.float()


def test_warm_up_fits_state_only_unicycles_and_the_latent_controls_identify_the_true_ones(
) -> None:
    """On state-only unicycle data the warmed-up dynamics explain the transitions, and
    the latent controls are the true (turn rate, acceleration) up to a linear map
    (R^2 of the true controls regressed on the latent ones). The earlier per-step
    latent parameters, one Adam step each per epoch, left the dynamics loss at 0.37 on
    such data."""
    x, u_true = _unicycles()
    torch.manual_seed(0)
    ld = LearnedDynamics(4, 2, 0.1, hidden=32, control_affine=True)
    ld.fit_normalisation(x)
    loss = fit_dynamics(ld, x, steps=400, lr=1e-2, tol=1e-4, seed=0)
    assert loss < 0.02
    with torch.no_grad():
        lat = ld.latent_controls(x[:, :-1], x[:, 1:]).reshape(-1, 2).double()
    A = torch.cat([lat, torch.ones(lat.shape[0], 1, dtype=lat.dtype)], dim=1)
    target = u_true.reshape(-1, 2).double()
    coef = torch.linalg.lstsq(A, target).solution
    r2 = 1 - ((A @ coef - target) ** 2).sum(0) / ((target - target.mean(0)) ** 2).sum(0)
    assert bool((r2 > 0.9).all()), r2
    # negative control: an unfitted network's latent controls do not identify them
    fresh = LearnedDynamics(4, 2, 0.1, hidden=32, control_affine=True)
    fresh.fit_normalisation(x)
    with torch.no_grad():
        lat0 = fresh.latent_controls(x[:, :-1], x[:, 1:]).reshape(-1, 2).double()
    A0 = torch.cat([lat0, torch.ones(lat0.shape[0], 1, dtype=lat0.dtype)], dim=1)
    c0 = torch.linalg.lstsq(A0, target).solution
    r2_0 = 1 - ((A0 @ c0 - target) ** 2).sum(0) / ((target - target.mean(0)) ** 2).sum(0)
    assert float(r2_0.min()) < float(r2.min()) - 0.1


def test_innovation_gauge_puts_the_mean_motion_in_the_drift() -> None:
    """Double integrators pulled to the origin (a = -p - v + noise): under the physics
    gauge the latent controls carry the whole acceleration, under the innovation gauge
    the drift learns its mean and the latent controls keep only the noise, so their
    energy falls well below the physics gauge's."""
    g = torch.Generator().manual_seed(3)
    dyn = dynamics_by_name("double_integrator", 0.1)
    E, T, N = 30, 30, 2
    x = torch.cat([3 * torch.rand(E, N, 2, generator=g) - 1.5, torch.zeros(E, N, 2)], -1)
    xs = [x.double()]
    for _ in range(T):
        p, v = xs[-1][..., :2], xs[-1][..., 2:]
        a = -p - v + 0.1 * torch.randn(E, N, 2, generator=g, dtype=torch.float64)
        xs.append(dyn(xs[-1].reshape(-1, 4), a.reshape(-1, 2)).reshape(E, N, 4))
    states = torch.stack(xs, 1).float()
    energy = {}
    for basis in ("orthonormal", "innovation"):
        torch.manual_seed(0)
        ld = LearnedDynamics(4, 2, 0.1, hidden=32, control_affine=True, control_basis=basis)
        ld.fit_normalisation(states)
        loss = fit_dynamics(ld, states, steps=300, lr=1e-2, tol=0.0, seed=0)
        with torch.no_grad():
            u = ld.latent_controls(states[:, :-1], states[:, 1:])
            resid = ((ld(states[:, :-1], u) - states[:, 1:]) / ld.dx_std) ** 2
        assert float(resid.mean()) < 0.05, (basis, loss)  # both explain the transitions
        energy[basis] = float((u ** 2).mean())
    assert energy["innovation"] < 0.3 * energy["orthonormal"], energy
