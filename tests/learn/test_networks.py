"""The networks: CostNet's control derivatives against finite differences and autograd,
the exact and diagonal log-determinants, the policies' shapes and agent-count
invariance."""

from __future__ import annotations

import pytest
import torch

from madg.learn.losses import log_det
from madg.learn.networks import CostNet, EgoPolicy, JointPolicy, relative_states

torch.set_default_dtype(torch.float32)


def _cost(context: str = "joint", activation: str = "silu", layers: int = 2, prior: float = 0.0,
          form: str = "mlp") -> CostNet:
    net = CostNet(N=3, n=4, m=2, d=3, hidden=16, layers=layers, activation=activation,  # type: ignore[arg-type]
                  context=context, pooling="mean", control_prior=prior, form=form,
                  residual=0.7).double()
    if form == "quadratic":  # move away from the initial P = I, mu = 0
        with torch.no_grad():
            for p in (net.mu.weight, net.chol.weight, net.chol.bias):
                p.add_(0.5 * torch.randn_like(p))
    return net


def _inputs(net: CostNet, S: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.randn(S, 3, 4, dtype=torch.float64)
    e = torch.randn(S, 3, 3, dtype=torch.float64)
    ctx = net.context(x, relative_states(x), e).reshape(S * 3, -1)
    return ctx, torch.randn(S * 3, 2, dtype=torch.float64)


@pytest.mark.parametrize("activation", ["silu", "softplus", "tanh"])
@pytest.mark.parametrize("context,form", [("joint", "mlp"), ("pooled", "mlp"),
                                          ("joint", "quadratic"), ("pooled", "quadratic")])
def test_cost_hessian_matches_finite_differences(activation: str, context: str, form: str) -> None:
    net = _cost(context, activation, layers=3, prior=0.5, form=form)
    ctx, u = _inputs(net)
    c, g, H = net.derivatives(ctx, u, "full")
    _, g_d, h_d = net.derivatives(ctx, u, "diagonal")
    torch.testing.assert_close(c, net(ctx, u), rtol=0, atol=1e-12)
    eps = 1e-4
    fd_g = torch.zeros_like(g)
    fd_H = torch.zeros_like(H)
    for k in range(2):
        du = torch.zeros_like(u)
        du[:, k] = eps
        fd_g[:, k] = (net(ctx, u + du) - net(ctx, u - du)) / (2 * eps)
        _, gp, _ = net.derivatives(ctx, u + du, "full")
        _, gm, _ = net.derivatives(ctx, u - du, "full")
        fd_H[:, :, k] = (gp - gm) / (2 * eps)
        # second differences of the value itself, independent of the gradient code
        fd_hkk = (net(ctx, u + du) - 2 * net(ctx, u) + net(ctx, u - du)) / eps**2
        torch.testing.assert_close(h_d[:, k], fd_hkk, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(g, fd_g, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(H, fd_H, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(g_d, g)
    torch.testing.assert_close(h_d, torch.diagonal(H, dim1=-2, dim2=-1))
    assert H.abs().max() > 1e-3  # smooth activations: not identically zero
    torch.testing.assert_close(H, H.transpose(-1, -2))


@pytest.mark.parametrize("form", ["mlp", "quadratic"])
def test_cost_hessian_matches_autograd_and_is_differentiable(form: str) -> None:
    net = _cost(form=form)
    ctx, u = _inputs(net, 3)
    _, _, H = net.derivatives(ctx, u, "full")
    for s in range(u.shape[0]):
        ref = torch.autograd.functional.hessian(
            lambda v, s=s: net(ctx[s : s + 1], v[None]).sum(), u[s])
        torch.testing.assert_close(H[s], ref, rtol=1e-10, atol=1e-12)
    # the Hessian is a differentiable function of the parameters (the ECE entropy term)
    H.sum().backward()
    w = net.f.u_in.weight if form == "mlp" else net.chol.weight
    assert w.grad is not None and w.grad.abs().sum() > 0


def test_quadratic_cost_is_bounded_by_its_quadratic_part() -> None:
    """|c - (b + 1/2 (u - mu)'P(u - mu))| <= A everywhere: no hidden wells."""
    net = _cost(form="quadratic")
    ctx, _ = _inputs(net, 2)
    u = 30 * torch.randn(ctx.shape[0], 500, 2, dtype=torch.float64)
    _, mu, P, b = net._quadratic(ctx)
    d = u - mu.unsqueeze(1)
    quad = b.unsqueeze(1) + 0.5 * torch.einsum("ski,sij,skj->sk", d, P, d)
    assert ((net(ctx.unsqueeze(1), u) - quad).abs() <= net.residual + 1e-12 * quad.abs()).all()
    assert (torch.linalg.eigvalsh(P) > 0).all()


def test_relu_cost_has_zero_control_hessian() -> None:
    """The prototype's defect, kept visible: a ReLU CostNet is piecewise linear in u."""
    net = _cost(activation="relu")
    ctx, u = _inputs(net)
    _, _, H = net.derivatives(ctx, u, "full")
    assert torch.count_nonzero(H) == 0


def test_exact_and_diagonal_log_det_agree_where_the_hessian_is_diagonal() -> None:
    net = _cost(layers=1, prior=1.0)
    with torch.no_grad():  # every hidden unit sees one control: a separable, diagonal H
        mask = torch.zeros_like(net.f.u_in.weight)
        mask[0::2, 0] = 1.0
        mask[1::2, 1] = 1.0
        net.f.u_in.weight.mul_(mask)
    ctx, u = _inputs(net)
    _, _, H = net.derivatives(ctx, u, "full")
    assert torch.allclose(H[:, 0, 1], torch.zeros_like(H[:, 0, 1]), atol=1e-14)
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    torch.testing.assert_close(log_det(diag, "diagonal"), log_det(H, "exact"), rtol=0, atol=1e-10)
    ref = torch.logdet(H)  # where H is positive definite the soft floor is inactive
    pd = (torch.linalg.eigvalsh(H) > 0.05).all(-1)
    assert pd.any()
    torch.testing.assert_close(log_det(H, "exact")[pd], ref[pd], rtol=0, atol=1e-6)


def test_exact_and_diagonal_log_det_differ_when_the_hessian_is_not_diagonal() -> None:
    """Negative control: with couplings between the controls the diagonal product is
    only an approximation (Hadamard's inequality: det H <= prod diag H for PD H)."""
    A = torch.tensor([[2.0, 1.5], [1.5, 2.0]], dtype=torch.float64)
    diag = torch.diagonal(A)
    assert log_det(diag, "diagonal") > log_det(A, "exact") + 0.5
    torch.testing.assert_close(log_det(A, "exact"), torch.logdet(A))


def test_policies_shapes_and_ego_policy_handles_any_number_of_agents() -> None:
    joint = JointPolicy(N=2, n=4, m=2, d=3, hidden=8, layers=2, activation="silu", layer_norm=False)
    x, e = torch.randn(5, 2, 4), torch.randn(5, 2, 3)
    assert joint(x, relative_states(x), e).shape == (5, 2, 2)
    for pooling in ("mean", "max", "attention"):
        ego = EgoPolicy(n=4, m=2, d=3, hidden=8, layers=2, activation="silu", layer_norm=True,
                        pooling=pooling)
        for N in (1, 2, 4):
            x, e = torch.randn(5, 7, N, 4), torch.randn(5, 7, N, 3)
            out = ego(x, relative_states(x), e)
            assert out.shape == (5, 7, N, 2) and torch.isfinite(out).all()
        # permuting the agents permutes the controls (one shared network)
        x, e = torch.randn(3, 3, 4), torch.randn(3, 3, 3)
        perm = torch.tensor([2, 0, 1])
        a = ego(x, relative_states(x), e)[:, perm]
        b = ego(x[:, perm], relative_states(x[:, perm]), e[:, perm])
        torch.testing.assert_close(a, b)
