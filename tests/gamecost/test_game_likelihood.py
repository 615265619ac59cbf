"""The equilibrium likelihood of the learned game: closed form, gradient flow."""

from __future__ import annotations

import math

import pytest
import torch

from madg.game.dynamics import DoubleIntegrator
from madg.learn.game_cost import GameCostNet, GameCostSpec
from madg.learn.game_likelihood import game_log_likelihood
from madg.learn.game_train import LearnedDynamics


def test_one_step_likelihood_is_the_closed_form_gaussian() -> None:
    """Horizon 1, one agent, no terminal cost: the ECE policy is N(0, tau R^-1) (the cost
    is 1/2 u'Ru plus terms without u), so the likelihood is that Gaussian's density."""
    net = GameCostNet(GameCostSpec()).double()
    with torch.no_grad():
        net.control_head.weight.normal_()
        net.control_std.copy_(torch.tensor([0.7, 1.3]))
    B, tau = 5, 0.5
    x = torch.randn(B, 2, 1, 4)
    u = torch.randn(B, 1, 1, 2)
    e = torch.randn(B, 1, 8)
    lik = game_log_likelihood(net, DoubleIntegrator(0.1).jacobians, x, u, e, temperature=tau)
    R = net.control_matrix(e[:, 0]) / torch.outer(net.control_std, net.control_std)
    dist = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64),
                                                  covariance_matrix=tau * torch.linalg.inv(R))
    torch.testing.assert_close(lik.log_prob[:, 0, 0], dist.log_prob(u[:, 0, 0]))
    assert bool(lik.ok.all())
    # negative control: a larger control is less likely
    lik2 = game_log_likelihood(net, DoubleIntegrator(0.1).jacobians, x, 3 * u, e, temperature=tau)
    assert bool((lik2.log_prob < lik.log_prob).all())
    assert math.isfinite(float(lik.log_prob.detach().sum()))


def test_control_noise_adds_its_covariance_to_the_equilibriums() -> None:
    """With observation noise sigma the one-step likelihood is N(0, tau R^-1 + sigma^2 I)
    (closed form); sigma -> 0 recovers the noiseless likelihood, and the noise bounds the
    penalty of a control the equilibrium calls nearly impossible."""
    net = GameCostNet(GameCostSpec()).double()
    with torch.no_grad():
        net.control_head.weight.normal_()
        net.control_std.copy_(torch.tensor([0.7, 1.3]))
    B, tau, sigma = 5, 0.5, 0.3
    x, u, e = torch.randn(B, 2, 1, 4), torch.randn(B, 1, 1, 2), torch.randn(B, 1, 8)
    jac = DoubleIntegrator(0.1).jacobians
    lik = game_log_likelihood(net, jac, x, u, e, temperature=tau, control_noise=sigma)
    R = net.control_matrix(e[:, 0]) / torch.outer(net.control_std, net.control_std)
    cov = tau * torch.linalg.inv(R) + sigma ** 2 * torch.eye(2, dtype=torch.float64)
    dist = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64),
                                                  covariance_matrix=cov)
    torch.testing.assert_close(lik.log_prob[:, 0, 0], dist.log_prob(u[:, 0, 0]))
    plain = game_log_likelihood(net, jac, x, u, e, temperature=tau)
    tiny = game_log_likelihood(net, jac, x, u, e, temperature=tau, control_noise=1e-7)
    torch.testing.assert_close(tiny.log_prob, plain.log_prob)
    # a confident equilibrium (small tau) and a far control: the noise caps the penalty
    far = 30 * u
    sharp = game_log_likelihood(net, jac, x, far, e, temperature=1e-4)
    capped = game_log_likelihood(net, jac, x, far, e, temperature=1e-4, control_noise=sigma)
    bound = -(far[:, 0, 0] ** 2).sum(-1) / (2 * sigma ** 2) - math.log(2 * math.pi * sigma ** 2)
    assert bool((capped.log_prob[:, 0, 0] >= bound - 1e-9).all())
    assert bool((sharp.log_prob[:, 0, 0] < bound).all())


@pytest.mark.parametrize("affine", [False, True])
def test_every_parameter_gets_a_gradient_and_a_detached_cost_none(affine: bool) -> None:
    """Every parameter of the cost, the embeddings and the learned dynamics
    (DynamicsNet) gets a non-zero finite gradient from the equilibrium likelihood,
    except the networks' output biases: constant offsets of a cost, and of the dynamics'
    step, which the expansion only sees through its derivatives (they get none, and
    must get none). With the orthonormal control basis the drift is projected off the
    state-dependent span of G, so its output bias is no constant offset of the step and
    gets a gradient like the rest."""
    net = GameCostNet(GameCostSpec(terminal=True))
    dyn = LearnedDynamics(4, 2, 0.1, control_affine=affine)  # unit control response too
    B, T, N = 3, 6, 2
    x, u = torch.randn(B, T + 1, N, 4), torch.randn(B, T, N, 2)
    e = torch.randn(B, N, 8, requires_grad=True)
    lik = game_log_likelihood(net, dyn.jacobians, x, u, e)
    assert bool(lik.ok.all())
    lik.log_prob.sum().backward()
    offsets = {"self_net.out.bias", "pair_net.out.bias", "terminal_net.out.bias"}
    if not affine:
        offsets.add("dynamics.net.net.out.bias")
    named = [*net.named_parameters(), *[(f"dynamics.{k}", p) for k, p in dyn.named_parameters()]]
    assert len(named) > 20
    for name, p in named:
        if name in offsets:
            assert p.grad is None or float(p.grad.abs().sum()) == 0.0, name
            continue
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
        assert float(p.grad.abs().sum()) > 0, name
    assert e.grad is not None and bool(torch.isfinite(e.grad).all())
    assert bool((e.grad.abs().sum(-1) > 0).all())  # every agent's own embedding
    # negative control: a detached cost passes no gradient to its parameters, while the
    # embeddings' and the dynamics' gradients still flow (the graph is there)
    net.zero_grad(set_to_none=True)
    dyn.zero_grad(set_to_none=True)
    e.grad = None
    for p in net.parameters():
        p.requires_grad_(False)
    lik = game_log_likelihood(net, dyn.jacobians, x, u, e)
    lik.log_prob.sum().backward()
    assert all(p.grad is None for p in net.parameters())
    assert e.grad is not None and float(e.grad.abs().sum()) > 0
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in dyn.parameters())
    # and with the embeddings detached as well, nothing of the cost is left to train
    lik = game_log_likelihood(net, DoubleIntegrator(0.1).jacobians, x, u, e.detach())
    assert not lik.log_prob.requires_grad


def test_likelihood_is_invariant_to_the_batch() -> None:
    """A batch of episodes gives each episode's likelihood alone."""
    net = GameCostNet(GameCostSpec())
    dyn = DoubleIntegrator(0.1)
    x, u, e = torch.randn(4, 9, 2, 4), torch.randn(4, 8, 2, 2), torch.randn(4, 2, 8)
    whole = game_log_likelihood(net, dyn.jacobians, x, u, e).log_prob
    one = game_log_likelihood(net, dyn.jacobians, x[2:3], u[2:3], e[2:3]).log_prob
    torch.testing.assert_close(whole[2:3], one, rtol=1e-4, atol=1e-5)


def test_agrees_with_the_generic_equilibrium_likelihood() -> None:
    """The learned cost's exact expansion gives madg.solve.likelihood's number (which
    expands the GameCost by autodiff), convexification off on both sides."""
    from madg.learn.game_train import GameModel, GameTrainSettings
    from madg.solve.ilq import SolverSettings
    from madg.solve.likelihood import equilibrium_log_likelihood

    net = GameCostNet(GameCostSpec(terminal=True)).double()
    B, T, N = 3, 5, 2
    x, u, e = torch.randn(B, T + 1, N, 4), torch.randn(B, T, N, 2), torch.randn(B, N, 8)
    mine = game_log_likelihood(net, DoubleIntegrator(0.1).jacobians, x, u, e, temperature=0.7)
    model = GameModel(cost=net, dynamics=DoubleIntegrator(0.1), dynamics_name="double_integrator",
                      dt=0.1, embeddings=e, settings=GameTrainSettings())
    game = model.game(e, T)
    theirs = equilibrium_log_likelihood(
        game, x.reshape(B, T + 1, -1), u.reshape(B, T, -1), temperature=0.7,
        settings=SolverSettings(convexify=False, control_regularization=1e-12))
    ok = mine.ok & theirs.ok
    assert bool(ok.any())
    torch.testing.assert_close(mine.log_prob[ok], theirs.log_prob[ok], rtol=1e-6, atol=1e-6)
