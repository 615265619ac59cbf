r"""The loss terms of the paper (Sec. III), each a small function returning
``(value, metrics)``, and :func:`compute_losses`, their weighted sum on a batch.

Every term is a mean over samples, agents and window steps, so a batch's loss is the
mean of its samples' losses (what makes data-parallel training exact).

The ECE terms (derivation, with the signs used here; also in docs/model.md).
Under the entropic cost equilibrium agent i's control is distributed as
p(u_i | x) = exp(-C_i(x, u_i) / tau) / Z_i(x), tau the temperature. Expand C_i to second
order around its minimiser u*_i, with H_i the Hessian of C_i in u_i (Laplace):
    Z_i = exp(-C_i(u*) / tau) (2 pi tau)^{m/2} det(H_i)^{-1/2},
    -tau log p(u_obs) = C_i(u_obs) - C_i(u*) - (tau/2) log det H_i + const.      (1)
The second equality is the negative log-likelihood of a demonstrated control: a cost
difference minus half the log-determinant. Its last two terms, -tau log Z_i = C_i(u*)
+ (tau/2) log det H_i, are the agent's free energy ("the cost plus the entropy-weighted
log-determinant" of the paper): minimising it over u gives the mean of
exp(-C_i/tau) to first order in tau (its gradient (tau/2) d log det H is the skewness
correction from the mode to the mean).

So the two parties get two objectives on one expression:
* CostNet and the embeddings minimise (1) with u* the policy's control: lower the cost
  of demonstrated controls, raise it at the policy's control, sharpen the curvature
  until exp(-C/tau) has the demonstrations' spread;
* PolicyNet minimises the free energy C_i(u_pi) + (tau/2) log det H_i(u_pi): its
  control is pushed to the minimiser (to first order, the mean) of the learned cost.
Both come from one loss by feeding CostNet the policy's control through a gradient
reversal (identity forward, negated gradient backward):
    L_ece     = w_ece     * mean[C(u_obs) - C(R(u_pi))]
    L_entropy = w_entropy * mean[-1/2 log det H(R(u_pi))],     tau = w_entropy / w_ece.
CostNet's gradient of L_ece + L_entropy is that of (1); the policy's (through R) is that
of the free energy. Curvatures are taken in normalised control units and pass through a
soft floor before the log (a non-convex cost gets a finite gradient towards convexity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from madg.learn.config import TERMS, LossConfig
from madg.learn.model import MADGModel
from madg.learn.windows import Batch


class _ReverseGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx: object, x: Tensor) -> Tensor:  # type: ignore[override]
        return x.view_as(x)

    @staticmethod
    def backward(ctx: object, g: Tensor) -> Tensor:  # type: ignore[override]
        return -g


def reverse_grad(x: Tensor) -> Tensor:
    """Identity in the forward pass, negated gradient in the backward pass."""
    return _ReverseGrad.apply(x)  # type: ignore[no-untyped-call, no-any-return]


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


def ece_loss(cost_demo: Tensor, cost_policy: Tensor) -> tuple[Tensor, EceMetrics]:
    """Cost term of the ECE loss, mean[C(u_obs) - C(u_pi)] (see the module docstring;
    ``cost_policy`` must be evaluated at the policy's control through
    :func:`reverse_grad` for the policy to be pushed to the cost's minimiser)."""
    value = (cost_demo - cost_policy).mean()
    return value, EceMetrics(cost_demo=cost_demo.detach().mean(),
                             cost_policy=cost_policy.detach().mean())


def soft_floor(h: Tensor, floor: float) -> Tensor:
    """floor * softplus(h / floor): ~h for h >> floor, positive everywhere."""
    return floor * torch.nn.functional.softplus(h / floor)


def curvatures(hessian: Tensor, mode: str = "diagonal") -> Tensor:
    """The curvatures (..., m) whose log-sum is the log-determinant: the diagonal itself
    (``mode="diagonal"``, hessian given as its diagonal (..., m)) or the eigenvalues of
    the full Hessians (..., m, m) (``"exact"``)."""
    if mode == "diagonal":
        return hessian
    if mode == "exact":
        if hessian.ndim < 2 or hessian.shape[-1] != hessian.shape[-2]:
            raise ValueError("the exact log det needs full Hessians (..., m, m)")
        return torch.linalg.eigvalsh(0.5 * (hessian + hessian.transpose(-1, -2)))
    raise ValueError(f"unknown log-det mode {mode!r}; choose 'diagonal' or 'exact'")


def log_det(hessian: Tensor, mode: str = "diagonal", floor: float = 1e-3,
            maximum: float = 1e4) -> Tensor:
    """log det of control Hessians: the sum of the log diagonal entries
    (``mode="diagonal"``, hessian (..., m) holding the diagonal: the paper's product of
    the diagonal) or of the log eigenvalues (``"exact"``, hessian (..., m, m)). Each
    curvature passes :func:`soft_floor` and is clipped at ``maximum``."""
    logs = torch.log(soft_floor(curvatures(hessian, mode), floor))
    return torch.clamp(logs, max=math.log(maximum)).sum(-1)


def entropy_loss(hessian: Tensor, mode: str = "diagonal", floor: float = 1e-3,
                 maximum: float = 1e4) -> tuple[Tensor, EntropyMetrics]:
    """Entropy term of the ECE loss, mean[-1/2 log det H] (the Laplace entropy of the
    control distribution up to a constant; see the module docstring for the sign).
    ``hessian`` as for :func:`log_det`."""
    h = curvatures(hessian, mode)
    logs = torch.clamp(torch.log(soft_floor(h, floor)), max=math.log(maximum)).sum(-1)
    return -0.5 * logs.mean(), EntropyMetrics(
        logdet=logs.detach().mean(), nonconvex=(h.detach() <= 0).any(-1).to(logs.dtype).mean()
    )


# ---- the total ---------------------------------------------------------------------


@dataclass(frozen=True)
class LossOutput:
    """total: the weighted sum; terms: each term's unweighted value (TERMS order);
    metrics: diagnostics (detached)."""

    total: Tensor
    terms: dict[str, Tensor]
    metrics: dict[str, Tensor]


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
    if need_ece and batch.controls is not None:
        ctx = model.cost_context(xd, e_rep).reshape(B * L * N, -1)
        u_obs = model.norm_control(batch.controls).reshape(B * L * N, -1)
        u_rev = reverse_grad(model.norm_control(u_pi)).reshape(B * L * N, -1)
        c_demo = model.cost(ctx, u_obs)
        if config.entropy > 0:
            hmode = "diagonal" if config.logdet == "diagonal" else "full"
            c_pi, grad, hess = model.cost.derivatives(ctx, u_rev, hmode)
            terms["entropy"], hm = entropy_loss(hess, config.logdet, config.hessian_floor,
                                                config.hessian_max)
            metrics.update(hm.as_dict("entropy_"))
            metrics["ece_grad_norm"] = grad.detach().norm(dim=-1).mean()
        else:
            c_pi = model.cost(ctx, u_rev)
            terms["entropy"] = zero
        terms["ece"], cm = ece_loss(c_demo, c_pi)
        metrics.update(cm.as_dict("ece_"))
    else:
        terms["ece"] = zero
        terms["entropy"] = zero
    weights = config.weights
    total = sum((weights[k] * terms[k] for k in TERMS), zero)
    return LossOutput(total=total, terms={k: terms[k] for k in TERMS}, metrics=metrics)
