r"""The loss terms of the paper (Sec. III), each a small function returning
``(value, metrics)``, and :func:`compute_losses`, their weighted sum on a batch.

Every term is a mean over samples, agents and window steps, so a batch's loss is the
mean of its samples' losses (what makes data-parallel training exact).

The ECE terms (derivation, with the signs used here; also in docs/model.md).
Under the entropic cost equilibrium agent i's control is distributed as
p(u_i | x) = exp(-C_i(x, u_i) / tau) / Z_i(x), tau the temperature. Expand C_i to second
order around its minimiser u*, H its Hessian in u_i (Laplace):
    Z_i = exp(-C_i(u*) / tau) (2 pi tau)^{m/2} det(H)^{-1/2},
    -tau log p(u_obs) = C_i(u_obs) - C_i(u*) - (tau/2) log det H + const.        (1)
The negative log-likelihood of a demonstrated control is a cost difference minus half
the log-determinant: minimising it lowers the cost of demonstrated controls, raises
the cost's minimum and sharpens the curvature until exp(-C/tau) has the
demonstrations' spread. (C(u*) + (tau/2) log det H = -tau log Z is the agent's free
energy: "the cost plus the entropy-weighted log-determinant" of the paper; (1) is the
demonstration's cost minus that free energy.)

The minimiser u* is estimated from the policy's control u_pi by one Newton step,
C(u*) ~ C(u_pi) - 1/2 g'H^-1 g (g, H the gradient and Hessian at u_pi). Without that
correction (u* := u_pi) the cost-net objective C(u_obs) - C(u_pi) is unbounded below
whenever u_pi is not exactly the minimiser (a steep slope at u_pi "explains" the
data), which made the policy's ECE gradient explode; with it, (1) is, for a quadratic
cost, exactly the Gaussian negative log-likelihood 1/2 (d + H^-1 g)'H(d + H^-1 g)
- (tau/2) log det H, d = u_obs - u_pi, bounded below.

So, with tau = w_entropy / w_ece and everything at the policy's detached control:
    L_ece     = w_ece     * mean[C(u_obs) - C(u_pi) + 1/2 g'H^-1 g + g.(u_pi - sg(u_pi))]
    L_entropy = w_entropy * mean[-1/2 log det H(u_pi)]
CostNet and the embeddings descend (1). The last ECE summand is zero in value; its
gradient in the policy is exactly that of C(u_pi) with CostNet frozen, so the policy
is pushed to a minimiser of the learned cost (the ECE policy's mean is the cost's
minimiser for a quadratic cost; the free energy's (tau/2) d log det H / du skewness
correction to the mean would need third derivatives and is not used). Curvatures are
taken in normalised control units and pass through a soft floor before the log (a
non-convex cost gets a finite gradient towards convexity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from madg.errors import InvalidValueError, ShapeError
from madg.learn.config import TERMS, LossConfig
from madg.learn.model import MADGModel
from madg.learn.windows import Batch

# ---- metrics ---------------------------------------------------------------------


@dataclass(frozen=True)
class Metrics:
    """Base of the metric dataclasses: detached scalar tensors."""

    def as_dict(self, prefix: str) -> dict[str, Tensor]:
        return {f"{prefix}{f.name}": getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class DynamicsMetrics(Metrics):
    position_rmse: Tensor
    """Root mean squared position error of the prediction, in the data's units."""


@dataclass(frozen=True)
class AccelerationMetrics(Metrics):
    rms: Tensor
    """Root mean squared planar acceleration the model produces."""


@dataclass(frozen=True)
class EmbeddingMetrics(Metrics):
    mean_norm: Tensor
    """Mean norm of the embeddings."""


@dataclass(frozen=True)
class EceMetrics(Metrics):
    cost_demo: Tensor
    """Mean learned cost of the demonstrated controls."""
    cost_policy: Tensor
    """Mean learned cost of the policy's controls."""
    newton: Tensor
    """Mean Newton decrement 1/2 g'H^-1 g at the policy's controls (0 when the policy
    sits at the cost's minimiser)."""


@dataclass(frozen=True)
class EntropyMetrics(Metrics):
    logdet: Tensor
    """Mean log-determinant of the control Hessian (normalised units)."""
    nonconvex: Tensor
    """Fraction of samples with a non-positive curvature."""


# ---- terms -----------------------------------------------------------------------


def dynamics_loss(predicted: Tensor, target: Tensor, scale: Tensor,
                  position: tuple[int, int] = (0, 1)) -> tuple[Tensor, DynamicsMetrics]:
    """Mean over samples of sum_k ((x_hat_k - x_k) / s_k)^2, s the standard deviation of
    the data's one-step increments: each dimension counts as much as its typical
    change. predicted, target (..., n); scale (n,)."""
    err = predicted - target
    value = ((err / scale) ** 2).sum(-1).mean()
    pos = err[..., list(position)].detach()
    return value, DynamicsMetrics(position_rmse=(pos * pos).sum(-1).mean().sqrt())


def acceleration_loss(acceleration: Tensor, scale: Tensor) -> tuple[Tensor, AccelerationMetrics]:
    """Mean squared magnitude of the accelerations the model produces (..., 2), divided
    by the data's mean squared acceleration ``scale`` (so a model as smooth as the data
    scores about 1)."""
    a2 = (acceleration * acceleration).sum(-1)
    return a2.mean() / scale.reshape(()), AccelerationMetrics(rms=a2.detach().mean().sqrt())


def embedding_loss(e: Tensor) -> tuple[Tensor, EmbeddingMetrics]:
    """Mean of (||e|| - 1)^2 over embeddings e (..., d): keeps them near the unit sphere."""
    norm = torch.sqrt((e * e).sum(-1) + 1e-12)
    return ((norm - 1) ** 2).mean(), EmbeddingMetrics(mean_norm=norm.detach().mean())


def policy_term(grad: Tensor, u: Tensor) -> Tensor:
    """sg(g) . (u - sg(u)) per sample: zero in value, and its gradient in the policy's
    parameters is that of the learned cost C(sg(theta), u_pi) (g = dC/du at u_pi), so
    descending it moves the policy's control towards a minimiser of the cost."""
    return (grad.detach() * (u - u.detach())).sum(-1)


def ece_loss(cost_demo: Tensor, cost_policy: Tensor, newton: Tensor | None = None,
             policy: Tensor | None = None) -> tuple[Tensor, EceMetrics]:
    """Cost term of the ECE loss (see the module docstring):
    mean[C(u_obs) - (C(u_pi) - newton) + policy].

    C(u_obs) - (C(u_pi) - newton) is the demonstrated control's cost above the cost's
    minimum, estimated by one Newton step from the policy's (detached) control
    (``newton`` = 1/2 g'H^-1 g, :func:`newton_decrement`; None: 0): it trains CostNet
    and the embeddings. ``policy`` (:func:`policy_term`) is zero in value and trains the
    policy; None: the policy gets no gradient from this term."""
    est_min = cost_policy if newton is None else cost_policy - newton
    per = cost_demo - est_min
    if policy is not None:
        per = per + policy
    zero = cost_demo.new_zeros(())
    return per.mean(), EceMetrics(
        cost_demo=cost_demo.detach().mean(), cost_policy=cost_policy.detach().mean(),
        newton=zero if newton is None else newton.detach().mean(),
    )


def newton_step(grad: Tensor, hessian: Tensor, mode: str = "diagonal", radius: float = 3.0
                ) -> tuple[Tensor, Tensor]:
    """Minimise the quadratic model g'd + 1/2 d'Hd of the cost around a control over
    the box |d_k| <= radius along each curvature direction (the coordinates for
    ``mode="diagonal"``, H by its diagonal (..., m); the eigenvectors of the full H
    (..., m, m) for ``"exact"``). Returns the step d (..., m) and the decrement
    -(g'd + 1/2 d'Hd) >= 0 (...,): 1/2 g'H^-1 g where the Newton step fits the box,
    growing only linearly in g outside it and where the cost is not convex (where the
    plain Newton step would be unbounded)."""
    if mode == "diagonal":
        g, h, V = grad, hessian, None
    elif mode == "exact":
        lam, V = torch.linalg.eigh(0.5 * (hessian + hessian.transpose(-1, -2)))
        g, h = (V.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1), lam
    else:
        raise InvalidValueError(f"unknown log-det mode {mode!r}; choose 'diagonal' or 'exact'")
    inside = (h > 0) & (g.abs() <= radius * h)
    h_in = torch.where(inside, h, torch.ones_like(h))
    step = torch.where(inside, -g / h_in, -radius * torch.sign(g))
    dec = torch.where(inside, 0.5 * g * g / h_in, radius * g.abs() - 0.5 * h * radius**2)
    if V is not None:
        step = (V @ step.unsqueeze(-1)).squeeze(-1)
    return step, dec.sum(-1)


def newton_decrement(grad: Tensor, hessian: Tensor, mode: str = "diagonal",
                     radius: float = 3.0) -> Tensor:
    """The decrement of :func:`newton_step`: how far the cost's quadratic model at a
    control falls below it at its (box-constrained) minimiser."""
    return newton_step(grad, hessian, mode, radius)[1]


def soft_floor(h: Tensor, floor: float) -> Tensor:
    """floor * softplus(h / floor): ~h for h >> floor, positive everywhere."""
    return floor * torch.nn.functional.softplus(h / floor)


def log_soft_floor(h: Tensor, floor: float) -> Tensor:
    """log(soft_floor(h)) without underflow: ~log h for h >> floor and
    log(floor) + h / floor (a linear penalty on negative curvature) for h << -floor."""
    z = h / floor
    safe = torch.clamp(z, min=-30.0)
    inner = torch.log(torch.nn.functional.softplus(safe))
    return math.log(floor) + torch.where(z > -30.0, inner, z)


def curvatures(hessian: Tensor, mode: str = "diagonal") -> Tensor:
    """The curvatures (..., m) whose log-sum is the log-determinant: the diagonal itself
    (``mode="diagonal"``, hessian given as its diagonal (..., m)) or the eigenvalues of
    the full Hessians (..., m, m) (``"exact"``)."""
    if mode == "diagonal":
        return hessian
    if mode == "exact":
        if hessian.ndim < 2 or hessian.shape[-1] != hessian.shape[-2]:
            raise ShapeError("the exact log det needs full Hessians (..., m, m)")
        return torch.linalg.eigvalsh(0.5 * (hessian + hessian.transpose(-1, -2)))
    raise InvalidValueError(f"unknown log-det mode {mode!r}; choose 'diagonal' or 'exact'")


def log_det(hessian: Tensor, mode: str = "diagonal", floor: float = 1e-3,
            maximum: float = 1e4) -> Tensor:
    """log det of control Hessians: the sum of the log diagonal entries
    (``mode="diagonal"``, hessian (..., m) holding the diagonal: the paper's product of
    the diagonal) or of the log eigenvalues (``"exact"``, hessian (..., m, m)). Each
    curvature passes :func:`soft_floor` and is clipped at ``maximum``."""
    logs = log_soft_floor(curvatures(hessian, mode), floor)
    return torch.clamp(logs, max=math.log(maximum)).sum(-1)


def entropy_loss(hessian: Tensor, mode: str = "diagonal", floor: float = 1e-3,
                 maximum: float = 1e4) -> tuple[Tensor, EntropyMetrics]:
    """Entropy term of the ECE loss, mean[-1/2 log det H] (the Laplace entropy of the
    control distribution up to a constant; see the module docstring for the sign).
    ``hessian`` as for :func:`log_det`."""
    h = curvatures(hessian, mode)
    logs = torch.clamp(log_soft_floor(h, floor), max=math.log(maximum)).sum(-1)
    return -0.5 * logs.mean(), EntropyMetrics(
        logdet=logs.detach().mean(), nonconvex=(h.detach() <= 0).any(-1).to(logs.dtype).mean()
    )


@dataclass(frozen=True)
class CorrectionMetrics(Metrics):
    ess: Tensor
    """Mean effective sample size of the importance sampler, as a fraction of K."""


def laplace_correction(cost: Any, ctx: Tensor, center: Tensor, hessian: Tensor,
                       log_z_laplace: Tensor | None, noise: Tensor, tau: float,
                       config: LossConfig) -> tuple[Tensor, CorrectionMetrics]:
    """tau * (log Z_hat - log Z_laplace), mean over samples.

    Z = integral of exp(-C(u)/tau) du is estimated by importance sampling from a fixed
    (detached) proposal, an even mixture of the Laplace Gaussian of the ECE policy at
    the estimated minimiser, N(center, s^2 tau H^-1) (s = correction_scale), and a broad
    Gaussian N(center, I) of the data's spread (controls are normalised; it keeps a
    cost from hiding mass where a collapsed Laplace Gaussian does not look):
    log Z_hat = logsumexp_k(-C(u_k)/tau - log q(u_k)) - log K. Added to the ECE and
    entropy terms (whose own -tau log Z_laplace it cancels), the sum is
    C(u_obs) + tau log Z_hat, the importance-sampled negative log-likelihood (guided
    cost learning's estimator). ``log_z_laplace`` None (tau = 0) gives 0."""
    if log_z_laplace is None:
        return ctx.new_zeros(()), CorrectionMetrics(ess=ctx.new_ones(()))
    S, K, m = noise.shape
    r2 = config.newton_radius**2
    if config.logdet == "diagonal":
        lam, V = hessian, None
    else:
        lam, V = torch.linalg.eigh(0.5 * (hessian + hessian.transpose(-1, -2)))
    curv = torch.exp(torch.clamp(log_soft_floor(lam, config.hessian_floor),
                                 max=math.log(config.hessian_max)))
    std = config.correction_scale * torch.sqrt(tau / torch.clamp(curv, min=1.0 / r2))

    def to_frame(d: Tensor) -> Tensor:  # control offsets -> curvature frame
        return d if V is None else (d.unsqueeze(-2) @ V.unsqueeze(1)).squeeze(-2)

    def from_frame(z: Tensor) -> Tensor:
        return z if V is None else (V.unsqueeze(1) @ z.unsqueeze(-1)).squeeze(-1)

    k_lap = (K + 1) // 2
    u = torch.cat([center.unsqueeze(1) + from_frame(std.unsqueeze(1) * noise[:, :k_lap]),
                   center.unsqueeze(1) + noise[:, k_lap:]], dim=1)  # (S, K, m)
    d = u - center.unsqueeze(1)
    z = to_frame(d) / std.unsqueeze(1)
    half_log_2pi = 0.5 * m * math.log(2 * math.pi)
    log_q_lap = -0.5 * (z * z).sum(-1) - torch.log(std).sum(-1, keepdim=True) - half_log_2pi
    log_q_broad = -0.5 * (d * d).sum(-1) - half_log_2pi
    log_q = (torch.logaddexp(log_q_lap, log_q_broad) - math.log(2.0)) if K > 1 else log_q_lap
    c = cost(ctx.unsqueeze(1), u)  # (S, K): the context projection is shared
    logw = -c / tau - log_q
    log_z = torch.logsumexp(logw, dim=1) - math.log(K)
    w = torch.softmax(logw.detach(), dim=1)
    ess = (1.0 / (w * w).sum(1)).mean() / K
    return (tau * (log_z - log_z_laplace)).mean(), CorrectionMetrics(ess=ess)


# ---- the total ---------------------------------------------------------------------


@dataclass(frozen=True)
class LossOutput:
    """total: the weighted sum; terms: each term's unweighted value (TERMS order);
    metrics: diagnostics (detached)."""

    total: Tensor
    terms: dict[str, Tensor]
    metrics: dict[str, Tensor]


def latent_controls(model: MADGModel, x: Tensor, x_next: Tensor, init: Tensor,
                    iterations: int = 3, damping: float = 1e-6) -> Tensor:
    """The controls (..., N, m) that best explain the transitions x -> x_next (..., N, n)
    under the model's dynamics: argmin_u ||(step(x, u) - x_next) / delta_std||^2 per
    (window, step, agent), by ``iterations`` damped Gauss-Newton steps from ``init``
    (the Jacobian by m forward-mode passes). Detached: the latent controls of state-only
    data under unknown dynamics, consistent with the DynamicsNet being trained."""
    scale = model.delta_std
    u = init.detach().clone()
    m = u.shape[-1]
    eye = torch.eye(m, dtype=u.dtype, device=u.device)
    x, x_next = x.detach(), x_next.detach()

    def resid(v: Tensor) -> Tensor:
        return (model.step(x, v) - x_next) / scale

    with torch.enable_grad():
        for _ in range(iterations):
            cols = [torch.func.jvp(resid, (u,), (eye[j].expand_as(u),)) for j in range(m)]
            r = cols[0][0].detach()
            J = torch.stack([c[1].detach() for c in cols], -1)  # (..., N, n, m)
            JtJ = J.transpose(-1, -2) @ J + damping * eye
            Jtr = (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
            du = torch.linalg.solve(JtJ, -Jtr)
            u = torch.where(torch.isfinite(du), u + du, u)
    return u.detach()


def compute_losses(model: MADGModel, batch: Batch, emb: Tensor, config: LossConfig) -> LossOutput:
    """Every loss term on a batch of windows with embeddings emb (B, N, d).

    The policy acts at the data's states x_t of each window step (for the ECE terms)
    and is rolled out with the dynamics from the window's first state (for the dynamics
    and acceleration terms); L = 1 is one-step prediction."""
    x = batch.states
    B, L = batch.size, batch.length
    N, d = x.shape[2], emb.shape[-1]
    xd = x[:, :L]
    e_rep = emb.unsqueeze(1).expand(B, L, N, d)
    u_pi = model.controls(xd, e_rep)  # (B, L, N, m) at the data's states
    preds, xh, uh = [], x[:, 0], u_pi[:, 0]
    for s in range(L):
        if s > 0:
            uh = model.controls(xh, emb)
        xh = model.step(xh, uh)
        preds.append(xh)
    pred = torch.stack(preds, 1)  # (B, L, N, n)
    terms: dict[str, Tensor] = {}
    metrics: dict[str, Tensor] = {}
    zero = x.new_zeros(())

    dyn, dm = dynamics_loss(pred, x[:, 1:], model.delta_std)
    metrics.update(dm.as_dict("dynamics_"))
    metrics["dynamics_policy"] = dyn.detach()
    if config.recorded_dynamics and batch.controls is not None and model.dynamics_net is not None:
        rec, _ = dynamics_loss(model.step(xd, batch.controls), x[:, 1:], model.delta_std)
        metrics["dynamics_recorded"] = rec.detach()
        dyn = dyn + rec
    terms["dynamics"] = dyn

    xr = torch.cat([x[:, :1], pred], 1)  # the rollout, from the data's first state
    v = model.velocity(xr)
    if v is not None:
        acc = (v[:, 1:] - v[:, :-1]) / model.spec.dt
    else:  # unknown layout: second difference of positions (x_{t0-1} from the data)
        p = torch.cat([batch.prev.unsqueeze(1), xr], 1)[..., :2]
        acc = (p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2]) / model.spec.dt**2
    terms["acceleration"], am = acceleration_loss(acc, model.accel_sq)
    metrics.update(am.as_dict("acceleration_"))

    terms["embedding"], em = embedding_loss(emb)
    metrics.update(em.as_dict("embedding_"))

    need_ece = config.ece > 0 or config.entropy > 0
    terms["correction"] = zero
    demo = batch.controls
    if need_ece and demo is None and model.dynamics_net is not None:
        demo = latent_controls(model, xd, x[:, 1:], u_pi)
    if need_ece and demo is not None:
        S = B * L * N
        ctx = model.cost_context(xd, e_rep).reshape(S, -1)
        u_obs = model.norm_control(demo).reshape(S, -1)
        u_n = model.norm_control(u_pi).reshape(S, -1)
        hmode = "diagonal" if config.logdet == "diagonal" else "full"
        # One forward-mode pass at the policy's (detached) control trains CostNet;
        # the policy descends the cost through its exact gradient there.
        c_pi, g_pi, h_pi = model.cost.derivatives(ctx, u_n.detach(), hmode)
        step, newton = newton_step(g_pi, h_pi, config.logdet, config.newton_radius)
        c_demo = model.cost(ctx, u_obs)
        terms["ece"], cm = ece_loss(c_demo, c_pi, newton, policy_term(g_pi, u_n))
        metrics.update(cm.as_dict("ece_"))
        terms["entropy"], hm = entropy_loss(h_pi, config.logdet, config.hessian_floor,
                                            config.hessian_max)
        metrics.update(hm.as_dict("entropy_"))
        if config.correction > 0 and config.ece > 0:
            K, m = config.correction_samples, u_n.shape[-1]
            noise = batch.noise
            if noise is None or noise.shape[-2] != K:
                gen = torch.Generator().manual_seed(0)
                noise = torch.randn(S, K, m, generator=gen, dtype=torch.float64)
            noise = noise.reshape(S, K, m).to(u_n)
            tau = config.entropy / config.ece
            ld = log_det(h_pi, config.logdet, config.hessian_floor, config.hessian_max)
            log_z_lap = (-(c_pi - newton) / tau + 0.5 * m * math.log(2 * math.pi * tau)
                         - 0.5 * ld) if tau > 0 else None
            terms["correction"], pm = laplace_correction(
                model.cost, ctx, u_n.detach() + step.detach(), h_pi.detach(), log_z_lap,
                noise, tau, config)
            metrics.update(pm.as_dict("correction_"))
    else:
        terms["ece"] = zero
        terms["entropy"] = zero
    weights = config.weights
    total = sum((weights[k] * terms[k] for k in TERMS), zero)
    return LossOutput(total=total, terms={k: terms[k] for k in TERMS}, metrics=metrics)
