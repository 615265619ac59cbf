"""The loss terms: where each sends its gradient, closed-form values, the ECE signs (the
policy descends the learned cost; demonstrated controls become likely under it)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from madg.learn.config import TERMS, LossConfig
from madg.learn.losses import (
    acceleration_loss,
    compute_losses,
    dynamics_loss,
    embedding_loss,
    entropy_loss,
    log_det,
    newton_decrement,
)
from madg.learn.model import MADGModel
from madg.learn.networks import FunctionCost, FunctionPolicy
from madg.learn.windows import Batch, gather, window_starts
from madg.testing import batch_of, goal_seeking, small_model

GROUPS = ("policy", "cost", "dynamics_net", "embeddings")


def _grad_groups(model: MADGModel, value: torch.Tensor) -> dict[str, float]:
    out = {}
    for g in GROUPS:
        params = [p for p in getattr(model, g).parameters()]
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        out[g] = sum(float(gr.abs().sum()) for gr in grads if gr is not None)
    return out


# which parameters each term must train (True) and must not touch (False)
EXPECTED = {
    "dynamics": {"policy": True, "cost": False, "dynamics_net": True, "embeddings": True},
    "acceleration": {"policy": True, "cost": False, "dynamics_net": True, "embeddings": True},
    "embedding": {"policy": False, "cost": False, "dynamics_net": False, "embeddings": True},
    "ece": {"policy": True, "cost": True, "dynamics_net": False, "embeddings": True},
    "entropy": {"policy": False, "cost": True, "dynamics_net": False, "embeddings": True},
}


@pytest.mark.parametrize("policy,context,length", [("joint", "joint", 1), ("ego", "pooled", 2)])
@pytest.mark.parametrize("logdet", ["diagonal", "exact"])
def test_every_term_trains_what_it_should_and_nothing_else(
    policy: str, context: str, length: int, logdet: str
) -> None:
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data, policy=policy, cost_context=context)
    batch = batch_of(episodes, 32, length)
    out = compute_losses(model, batch, model.embeddings(batch.slots),
                         LossConfig(logdet=logdet, rollout_steps=length))
    assert set(out.terms) == set(TERMS)
    for term, expected in EXPECTED.items():
        got = _grad_groups(model, out.terms[term])
        for group, should in expected.items():
            assert (got[group] > 0) == should, (term, group, got[group])


def test_recorded_controls_train_only_the_dynamics_network() -> None:
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data)
    batch = batch_of(episodes, 32)
    emb = model.embeddings(batch.slots)
    with_rec = compute_losses(model, batch, emb, LossConfig()).terms["dynamics"]
    no_rec = LossConfig(recorded_dynamics=False)
    without = compute_losses(model, batch, emb, no_rec).terms["dynamics"]
    diff = _grad_groups(model, with_rec - without)
    assert diff["dynamics_net"] > 0
    assert diff["policy"] == diff["cost"] == diff["embeddings"] == 0


def test_known_dynamics_have_no_parameters_and_acceleration_is_the_control() -> None:
    """Double integrator: the acceleration the model produces is its control exactly,
    so the term is mean ||u_pi||^2 / E_data ||a||^2 (closed form)."""
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data, dynamics="known")
    assert model.dynamics_net is None
    batch = batch_of(episodes, 16)
    out = compute_losses(model, batch, model.embeddings(batch.slots), LossConfig())
    u = model.controls(batch.states[:, 0], model.embeddings(batch.slots))
    torch.testing.assert_close(out.terms["acceleration"],
                               (u * u).sum(-1).mean() / model.accel_sq[0])
    # a perfect one-step prediction has zero dynamics loss; the data's own
    # accelerations score 1 by construction of the scale
    v, _ = dynamics_loss(batch.states[:, 1], batch.states[:, 1], model.delta_std)
    assert float(v) == 0.0
    acc = (episodes.states[:, 1:, :, 2:] - episodes.states[:, :-1, :, 2:]) / data.dt
    a_val, _ = acceleration_loss(acc, model.accel_sq)
    torch.testing.assert_close(a_val, torch.ones((), dtype=a_val.dtype))


def test_embedding_loss_is_zero_on_the_unit_sphere_and_pulls_towards_it() -> None:
    e = torch.randn(10, 2, 5, dtype=torch.float64)
    v, m = embedding_loss(e / e.norm(dim=-1, keepdim=True))
    assert float(v) < 1e-20 and abs(float(m.mean_norm) - 1) < 1e-9
    big = (3 * e / e.norm(dim=-1, keepdim=True)).requires_grad_(True)
    (g,) = torch.autograd.grad(embedding_loss(big)[0], big)
    assert ((g * big).sum(-1) > 0).all()  # descent shrinks the norm towards 1
    torch.testing.assert_close(embedding_loss(big)[0], torch.tensor(4.0, dtype=torch.float64))


def _free_policy(model: MADGModel, batch, init: torch.Tensor) -> torch.Tensor:
    """Replace the policy by free per-sample normalised controls (a leaf tensor)."""
    U = init.clone().requires_grad_(True)
    model.policy = FunctionPolicy(lambda x, rel, e: U)
    return U


def test_ece_policy_gradient_is_the_learned_cost_gradient_and_entropy_sends_none() -> None:
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data)
    batch = batch_of(episodes, 16)
    B, N = batch.states.shape[0], batch.states.shape[2]
    U = _free_policy(model, batch, torch.randn(B, 1, N, 2, dtype=torch.float64))
    emb = model.embeddings(batch.slots)
    out = compute_losses(model, batch, emb, LossConfig())
    (g_ece,) = torch.autograd.grad(out.terms["ece"], U, retain_graph=True)
    ctx = model.cost_context(batch.states[:, :1], emb.unsqueeze(1)).reshape(B * N, -1)
    _, g_cost, _ = model.cost.derivatives(ctx, U.detach().reshape(B * N, 2), "diagonal")
    # d(mean over the B*N samples of C)/dU: the policy descends the cost
    torch.testing.assert_close(g_ece.reshape(B * N, 2), g_cost / (B * N))
    g_ent = torch.autograd.grad(out.terms["entropy"], U, allow_unused=True)[0]
    assert g_ent is None or float(g_ent.abs().max()) == 0.0


def test_ece_loss_is_the_gaussian_likelihood_for_a_quadratic_cost() -> None:
    """C(u) = 1/2 (u - a)'A(u - a): with tau = 1 the ECE terms add up to the exact
    negative log-likelihood 1/2 (u_obs - a)'A(u_obs - a) - 1/2 log det A of
    N(a, A^-1), whatever the policy's control (the Newton step finds the minimum)."""
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data)
    batch = batch_of(episodes, 16)
    B, N = batch.states.shape[0], batch.states.shape[2]
    A = torch.tensor([[2.0, 0.6], [0.6, 1.0]], dtype=torch.float64)
    a = torch.tensor([0.3, -0.2], dtype=torch.float64)

    def quad(ctx: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        d = u - a - 0.1 * ctx[..., :2]  # the minimiser moves with the state
        return 0.5 * torch.einsum("...i,ij,...j->...", d, A, d)

    model.cost = FunctionCost(quad)
    # (within the Newton step's trust region of the minimiser)
    _free_policy(model, batch, 0.5 * torch.randn(B, 1, N, 2, dtype=torch.float64))
    emb = model.embeddings(batch.slots)
    cfg = LossConfig(ece=1.0, entropy=1.0, logdet="exact", correction_samples=4096)
    out = compute_losses(model, batch, emb, cfg)
    # the Laplace approximation is exact here, so its sampled correction vanishes
    # (up to the importance sampler's error)
    assert abs(float(out.terms["correction"].detach())) < 0.01
    ctx = model.cost_context(batch.states[:, :1], emb.unsqueeze(1)).reshape(B * N, -1)
    u_obs = model.norm_control(batch.controls).reshape(B * N, 2)
    d = u_obs - a - 0.1 * ctx[:, :2]
    nll = 0.5 * torch.einsum("si,ij,sj->s", d, A, d).mean() - 0.5 * torch.logdet(A)
    # (the curvature floors of 1e-3 perturb it by ~floor^2 / curvature)
    torch.testing.assert_close(out.terms["ece"] + out.terms["entropy"], nll, rtol=0, atol=1e-5)
    # the diagonal variant uses the diagonal of A in both the Newton step and log det;
    # its correction repairs the likelihood (in expectation; 8 samples here)
    out_d = compute_losses(model, batch, emb, replace(cfg, logdet="diagonal",
                                                      correction_samples=4096))
    assert float(out_d.terms["entropy"]) == pytest.approx(-0.5 * math.log(2.0 * 1.0))
    full = out_d.terms["ece"] + out_d.terms["entropy"] + out_d.terms["correction"]
    torch.testing.assert_close(full, nll, rtol=0, atol=0.02)


def test_policy_is_pushed_to_a_minimiser_of_the_learned_cost() -> None:
    data = goal_seeking(E=6, T=8)
    model, episodes = small_model(data, cost_hidden=32)
    batch = batch_of(episodes, 24)
    B, N = batch.states.shape[0], batch.states.shape[2]
    U = _free_policy(model, batch, 1.5 * torch.randn(B, 1, N, 2, dtype=torch.float64))
    emb = model.embeddings(batch.slots).detach()
    cfg = LossConfig(dynamics=0, acceleration=0, embedding=0, entropy=0, ece=1.0)
    ctx = model.cost_context(batch.states[:, :1], emb.unsqueeze(1)).reshape(B * N, -1)

    def grad_norm() -> float:
        _, g, _ = model.cost.derivatives(ctx, U.detach().reshape(B * N, 2), "diagonal")
        return float(g.detach().norm(dim=-1).mean())

    start = grad_norm()
    with torch.no_grad():
        c_start = float(model.cost(ctx, U.detach().reshape(B * N, 2)).mean())
    opt = torch.optim.Adam([U], lr=0.05)
    for _ in range(400):
        out = compute_losses(model, batch, emb, cfg)
        opt.zero_grad()
        out.terms["ece"].backward()
        opt.step()
    u = U.detach().reshape(B * N, 2)
    assert grad_norm() < 0.02 * start  # stationary ...
    c_end = model.cost(ctx, u).detach()
    assert float(c_end.mean()) < c_start
    for _ in range(5):  # ... and a minimum: every small perturbation costs more
        du = 0.05 * torch.randn_like(u)
        assert (model.cost(ctx, u + du) >= c_end - 1e-9).all()


def test_demonstrated_controls_become_likely_under_the_learned_cost() -> None:
    """Controls u = mu(x) + noise of known spread, the policy fixed at mu. Training
    CostNet (and the embeddings) with the ECE terms alone raises the exact, numerically
    normalised log-likelihood of fresh demonstrations (new noise draws) under
    exp(-C/tau), and tau H^-1 matches the noise variance; shifted controls stay
    unlikely."""
    data = goal_seeking(E=24, T=8, noise=0.0)
    model, episodes = small_model(data)
    gen = torch.Generator().manual_seed(1)
    sd = torch.tensor([0.5, 0.25], dtype=torch.float64)  # normalised control units
    ep, t0 = window_starts(episodes.num_episodes, episodes.horizon, 1)
    clean = gather(episodes, ep, t0, 1)
    mu = model.norm_control(clean.controls)  # (B, 1, N, 2), noise-free
    model.policy = FunctionPolicy(lambda x, rel, e: mu)

    def demos() -> Batch:
        u = mu + sd * torch.randn(mu.shape, generator=gen, dtype=torch.float64)
        return replace(clean, controls=model.denorm_control(u))

    train_b, test_b = demos(), demos()
    B, N = mu.shape[0], mu.shape[2]
    cfg = LossConfig(dynamics=0, acceleration=0, embedding=0, ece=1.0, entropy=1.0)

    def context() -> torch.Tensor:
        emb = model.embeddings(clean.slots)
        return model.cost_context(clean.states[:, :1], emb.unsqueeze(1)).reshape(B * N, -1)

    def loglik(b: Batch, shift: torch.Tensor | float = 0.0) -> float:
        """Mean exact log p(u) under exp(-C), normalised on a grid around mu."""
        r = torch.linspace(-4, 4, 81, dtype=torch.float64)
        grid = torch.stack(torch.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)
        with torch.no_grad():
            ctx = context()
            c = model.cost(ctx.unsqueeze(1), mu.reshape(B * N, 1, 2) + grid)
            logz = torch.logsumexp(-c, dim=1) + math.log(float(r[1] - r[0]) ** 2)
            u = model.norm_control(b.controls).reshape(B * N, 2) + shift
            return float((-model.cost(ctx, u) - logz).mean())

    before = loglik(test_b)
    params = list(model.cost.parameters()) + list(model.embeddings.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    for _ in range(200):
        noise = torch.randn(B, 1, N, cfg.correction_samples, 2, generator=gen, dtype=torch.float64)
        out = compute_losses(model, replace(train_b, noise=noise),
                             model.embeddings(clean.slots), cfg)
        opt.zero_grad()
        out.total.backward()
        opt.step()
    after = loglik(test_b)
    best = float(-(torch.log(2 * math.pi * sd.prod())) - 1.0)  # E log N(u; mu, diag sd^2)
    assert after > before + 1.0, (before, after, best)
    assert loglik(test_b, 3 * sd) < after - 5.0
    _, _, H = model.cost.derivatives(context(), mu.reshape(B * N, 2), "full")
    std = torch.diagonal(torch.linalg.inv(H), dim1=-2, dim2=-1).sqrt().median(0).values
    torch.testing.assert_close(std, sd, rtol=0.3, atol=0)


def test_log_det_soft_floor_is_finite_and_convexifying() -> None:
    h = torch.tensor([[-1.0, 2.0], [0.0, 1e-9], [-50.0, 3.0]], dtype=torch.float64,
                     requires_grad=True)
    v, m = entropy_loss(h, "diagonal", floor=1e-3)
    (g,) = torch.autograd.grad(v, h)
    assert torch.isfinite(v) and torch.isfinite(g).all()
    assert (g[h.detach() <= 0] < 0).all()  # descent raises non-positive curvatures
    assert float(m.nonconvex) == pytest.approx(1.0)
    # above the floor it is the plain log; above the maximum it is clipped
    x = torch.tensor([[0.5, 4.0]], dtype=torch.float64)
    torch.testing.assert_close(log_det(x), torch.log(x).sum(-1))
    torch.testing.assert_close(log_det(torch.tensor([[1e6, 1.0]], dtype=torch.float64),
                                       maximum=1e4), torch.tensor([math.log(1e4)],
                                                                  dtype=torch.float64))


def test_newton_decrement_closed_form() -> None:
    g = torch.tensor([[1.0, -2.0]], dtype=torch.float64)
    A = torch.tensor([[[2.0, 0.5], [0.5, 1.0]]], dtype=torch.float64)
    ref = 0.5 * (g @ torch.linalg.inv(A[0]) @ g.T).squeeze()
    torch.testing.assert_close(newton_decrement(g, A, "exact"), ref.reshape(1))
    torch.testing.assert_close(newton_decrement(g, torch.diagonal(A, dim1=-2, dim2=-1)),
                               torch.tensor([0.5 * (1 / 2 + 4 / 1)], dtype=torch.float64))
