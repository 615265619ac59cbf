"""An empirical Gaussian prior over each agent's private parameters, learned from the
training episodes of a data set, expressed in the agent's initial frame.

For agent i of an episode, z_i = (R_i' (g_i - p_i0), log w_i) in R^(2 + K): the goal in
the agent's initial frame (origin at its initial position p_i0, first axis along its
initial heading, see :func:`initial_frames`) and its log-weights. The prior is one
Gaussian N(mu, Sigma) over z, pooled over agents (the known scenarios' agents are
exchangeable) and fitted by the sample mean and covariance of the training episodes'
true parameters, with a variance floor (``floor`` squared on the diagonal) so that a
direction the training data pin exactly (the crossing's goals lie on the initial heading
line) stays a soft constraint.

The frame is computed from the observations only, by the same rule at training and test
time: with full states, the direction of the first observed velocity of at least
``min_speed`` (the initial velocity unless the agent starts at rest; the unicycle state's
initial heading whatever the speed), else the direction of the displacement from the
first to the last observed position, else the world x axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from madg.errors import DataError, ShapeError


def initial_frames(obs: Tensor, observed: Tensor, dynamics: str,
                   min_speed: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Origins (E, N, 2) and unit first axes (E, N, 2) of every agent's initial frame
    from observations (E, k+1, N, d) (d = 2: positions; else full states) with
    ``observed`` (E, k+1, N) marking the finite entries."""
    pos = obs[..., :2]
    E, k1, N, _ = pos.shape
    origin = pos[:, 0]
    t = torch.arange(k1).view(1, k1, 1).expand(E, k1, N)
    last = torch.where(observed, t, torch.full_like(t, -1)).amax(1)
    p_last = pos.gather(1, last.view(E, 1, N, 1).expand(E, 1, N, 2)).squeeze(1)
    disp = p_last - origin
    axis = torch.zeros_like(origin)
    axis[..., 0] = 1.0
    dn = disp.norm(dim=-1, keepdim=True)
    axis = torch.where(dn > 1e-3, disp / dn.clamp(min=1e-12), axis)
    if obs.shape[-1] > 2:
        x0 = obs[:, 0]
        if dynamics == "unicycle":
            head = x0[..., 3]
            axis = torch.stack([torch.cos(head), torch.sin(head)], -1)
        else:
            # The first observed velocity of at least min_speed (an agent that starts at
            # rest: the direction of its first accelerations).
            v = obs[..., 2:4]
            vn = v.norm(dim=-1, keepdim=True)
            fast = (vn.squeeze(-1) >= min_speed) & observed
            first = torch.where(fast, t, torch.full_like(t, k1)).amin(1)  # (E, N)
            pick = first.clamp(max=k1 - 1).view(E, 1, N, 1).expand(E, 1, N, 2)
            vf = v.gather(1, pick).squeeze(1)
            vf = vf / vf.norm(dim=-1, keepdim=True).clamp(min=1e-12)
            axis = torch.where((first < k1).unsqueeze(-1), vf, axis)
    return origin, axis


def to_frame(goals: Tensor, origin: Tensor, axis: Tensor) -> Tensor:
    """World goals (..., 2) in the frames (origin, first axis) (..., 2)."""
    d = goals - origin
    along = (d * axis).sum(-1)
    lateral = axis[..., 0] * d[..., 1] - axis[..., 1] * d[..., 0]
    return torch.stack([along, lateral], -1)


def from_frame(local: Tensor, origin: Tensor, axis: Tensor) -> Tensor:
    """Frame coordinates (..., 2) back to world goals (..., 2)."""
    normal = torch.stack([-axis[..., 1], axis[..., 0]], -1)
    return origin + local[..., :1] * axis + local[..., 1:2] * normal


@dataclass(frozen=True)
class ParameterPrior:
    """A Gaussian over z = (goal in the initial frame (2), log-weights (K)) per agent.

    Attributes:
        mean: (2 + K,) mu.
        covariance: (2 + K, 2 + K) Sigma (floored, positive definite).
        episodes: how many training episodes it was fitted on.
    """

    mean: Tensor
    covariance: Tensor
    episodes: int

    def __post_init__(self) -> None:
        D = self.mean.shape[-1]
        if self.mean.ndim != 1 or self.covariance.shape != (D, D) or D < 2:
            raise ShapeError("a ParameterPrior needs mean (2+K,) and covariance (2+K, 2+K)")

    @property
    def num_weights(self) -> int:
        return self.mean.shape[0] - 2

    def precision(self, free: Tensor) -> Tensor:
        """(D, D) precision of the marginal over the goal and the free weights (bool
        (K,)), zero-padded at the fixed weights (which are not fitted)."""
        keep = torch.cat([torch.ones(2, dtype=torch.bool), free.bool()])
        idx = torch.nonzero(keep).flatten()
        sub = self.covariance[idx][:, idx]
        out = torch.zeros_like(self.covariance)
        out[idx.unsqueeze(1), idx.unsqueeze(0)] = torch.linalg.inv(sub)
        return out

    def neg_log_density(self, local_goals: Tensor, log_weights: Tensor,
                        free: Tensor) -> Tensor:
        """(B,) sum over agents of 0.5 (z - mu)' Lambda (z - mu) (the Gaussian's negative
        log-density up to a constant) of goals (B, N, 2) in the frames and log-weights
        (B, N, K)."""
        z = torch.cat([local_goals, log_weights], -1) - self.mean.to(local_goals)
        lam = self.precision(free).to(z)
        return 0.5 * ((z @ lam) * z).sum((-1, -2))

    def sigma_points(self, count: int) -> Tensor:
        """(count, D) starts: the mean, then mean +- one standard deviation along the
        principal axes of Sigma in decreasing variance (+ first), cycled."""
        vals, vecs = torch.linalg.eigh(self.covariance)
        order = torch.argsort(vals, descending=True)
        pts = [self.mean]
        for j in order.tolist():
            step = vals[j].clamp(min=0).sqrt() * vecs[:, j]
            pts += [self.mean + step, self.mean - step]
        return torch.stack([pts[s % len(pts)] for s in range(count)])


def fit_prior(local_goals: Tensor, weights: Tensor, floor: float = 0.02) -> ParameterPrior:
    """The Gaussian of z over training agents: goals (E, N, 2) in their initial frames
    and true weights (E, N, K) > 0; ``floor`` (>= 0) is added to the standard deviation
    floor of every coordinate (as floor^2 on the covariance's diagonal)."""
    if local_goals.shape[:2] != weights.shape[:2] or local_goals.shape[-1] != 2:
        raise ShapeError("fit_prior needs goals (E, N, 2) and weights (E, N, K)")
    if local_goals.shape[0] < 2:
        raise DataError("an empirical prior needs at least 2 training episodes")
    if not bool((weights > 0).all()):
        raise DataError("the training weights must be positive (the prior is on log w)")
    z = torch.cat([local_goals, weights.log()], -1).reshape(-1, 2 + weights.shape[-1])
    z = z.to(torch.float64)
    mean = z.mean(0)
    c = z - mean
    cov = c.T @ c / max(z.shape[0] - 1, 1)
    cov = cov + floor**2 * torch.eye(cov.shape[0], dtype=cov.dtype)
    return ParameterPrior(mean=mean, covariance=cov, episodes=int(local_goals.shape[0]))
