"""Prediction metrics: pure functions of batch-first tensors.

Shapes follow the data set's: predicted and true states (E, T, N, n) for E episodes,
T evaluated steps (the predicted part only, see :mod:`madg.evaluate.protocol`), N agents
and n state entries per agent; planar positions are the state entries ``position``
(default (0, 1), as for every dynamics model in :mod:`madg.game.dynamics`).
Definitions (also in ``docs/evaluation.md``):

* position error e[e, t, i] = ||p_pred - p_true||_2;
* ADE: mean of e over steps (and episodes); FDE: e at the last step; "per agent" keeps
  the agent axis, "joint" averages over all agents of the scene as well;
* with S sampled predictions (E, S, T, N, n): marginal min-ADE takes the best sample per
  agent, joint min-ADE the best sample for the whole scene;
* error against horizon: mean of e per step ahead (T,);
* a collision: two agents closer than the sum of their radii at some evaluated step;
* goal reached: final position within ``threshold`` of the agent's goal;
* Wasserstein-1 distance of two empirical 1-D distributions: integral |F_a - F_b|;
* linear probe: least squares with an intercept fitted on one set and scored by R^2
  (1 - SS_res / SS_tot, SS_tot about the scored set's own mean) on another.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from madg.errors import ShapeError

Position = tuple[int, int]


def _check_pair(predicted: Tensor, target: Tensor) -> None:
    if predicted.ndim != 4 or predicted.shape != target.shape:
        raise ShapeError(
            f"predicted and target must both be (E, T, N, n) of one shape, got "
            f"{tuple(predicted.shape)} and {tuple(target.shape)}"
        )


def position_errors(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Euclidean position errors (E, T, N) of predicted against true states (E, T, N, n)
    (any leading axes: (..., n) -> (...))."""
    if predicted.shape != target.shape:
        raise ShapeError(
            f"predicted and target must have one shape, got {tuple(predicted.shape)} and "
            f"{tuple(target.shape)}"
        )
    d = predicted[..., list(position)] - target[..., list(position)]
    return torch.linalg.vector_norm(d, dim=-1)


def ade(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Joint average displacement error (0-d): mean position error over episodes, steps
    and agents."""
    _check_pair(predicted, target)
    return position_errors(predicted, target, position).mean()


def ade_per_agent(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Average displacement error of each agent (N,), over episodes and steps."""
    _check_pair(predicted, target)
    return position_errors(predicted, target, position).mean(dim=(0, 1))


def fde(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Joint final displacement error (0-d): position error at the last step, mean over
    episodes and agents."""
    _check_pair(predicted, target)
    return position_errors(predicted, target, position)[:, -1].mean()


def fde_per_agent(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Final displacement error of each agent (N,), mean over episodes."""
    _check_pair(predicted, target)
    return position_errors(predicted, target, position)[:, -1].mean(dim=0)


def error_by_horizon(predicted: Tensor, target: Tensor, position: Position = (0, 1)) -> Tensor:
    """Mean position error (T,) at each step ahead, over episodes and agents."""
    _check_pair(predicted, target)
    return position_errors(predicted, target, position).mean(dim=(0, 2))


def min_ade(
    samples: Tensor, target: Tensor, joint: bool = True, position: Position = (0, 1)
) -> Tensor:
    """Best-of-S average displacement error (0-d) of samples (E, S, T, N, n) against the
    truth (E, T, N, n).

    ``joint``: per episode, the one sample with the lowest scene ADE (the same sample for
    all agents); otherwise (marginal) each agent's own best sample.
    """
    if samples.ndim != 5 or samples.shape[:1] + samples.shape[2:] != target.shape:
        raise ShapeError(
            f"samples must be (E, S, T, N, n) matching target (E, T, N, n), got "
            f"{tuple(samples.shape)} and {tuple(target.shape)}"
        )
    err = position_errors(samples, target.unsqueeze(1).expand_as(samples), position)
    per_agent = err.mean(dim=2)  # (E, S, N)
    if joint:
        return per_agent.mean(-1).amin(1).mean()
    return per_agent.amin(1).mean()


# ---- interaction ----------------------------------------------------------------------
def agent_pairs(num_agents: int) -> Tensor:
    """The unordered agent pairs (P, 2), P = N (N - 1) / 2, in the order (0, 1), (0, 2),
    ..., (1, 2), ... used by :func:`pairwise_distances`."""
    return torch.combinations(torch.arange(num_agents), r=2)


def pairwise_distances(states: Tensor, position: Position = (0, 1)) -> Tensor:
    """Distances (E, T, P) between the positions of every agent pair of states
    (E, T, N, n); pairs as :func:`agent_pairs`."""
    if states.ndim != 4:
        raise ShapeError(f"states must be (E, T, N, n), got {tuple(states.shape)}")
    N = states.shape[2]
    if N < 2:
        raise ShapeError(f"pairwise distances need at least 2 agents, got N={N}")
    pairs = agent_pairs(N).to(states.device)
    p = states[..., list(position)]
    return torch.linalg.vector_norm(p[:, :, pairs[:, 0]] - p[:, :, pairs[:, 1]], dim=-1)


def min_distances(states: Tensor, position: Position = (0, 1)) -> Tensor:
    """Smallest distance (E,) between any two agents of each episode over its steps."""
    return pairwise_distances(states, position).flatten(1).amin(1)


def _pair_radius(radius: float | Tensor, states: Tensor) -> Tensor:
    """r_i + r_j per pair, broadcastable to (E, T, P); radius: float, (N,) or (E, N)."""
    E, _, N, _ = states.shape
    r = torch.as_tensor(radius, dtype=states.dtype, device=states.device)
    if r.ndim == 0:
        r = r.expand(N)
    if r.shape not in ((N,), (E, N)):
        raise ShapeError(
            f"radius must be a float, (N={N},) or (E={E}, N={N}), got {tuple(r.shape)}"
        )
    pairs = agent_pairs(N).to(states.device)
    s = r[..., pairs[:, 0]] + r[..., pairs[:, 1]]  # (P,) or (E, P)
    return s.unsqueeze(-2) if s.ndim == 2 else s


def collisions(states: Tensor, radius: float | Tensor, position: Position = (0, 1)) -> Tensor:
    """Whether each episode (E,) has two agents closer than r_i + r_j at some step;
    ``radius`` is one radius for all agents, (N,) per agent or (E, N) per episode."""
    d = pairwise_distances(states, position)
    return (d < _pair_radius(radius, states)).flatten(1).any(1)


def collision_rate(states: Tensor, radius: float | Tensor, position: Position = (0, 1)) -> Tensor:
    """Fraction (0-d) of episodes with a collision (:func:`collisions`)."""
    return collisions(states, radius, position).to(states.dtype).mean()


def goal_reached(
    states: Tensor, goals: Tensor, threshold: float, position: Position = (0, 1)
) -> Tensor:
    """Whether each agent (E, N) ends within ``threshold`` of its goal (E, N, 2)."""
    if states.ndim != 4 or goals.shape != (states.shape[0], states.shape[2], 2):
        raise ShapeError(
            f"goals must be (E, N, 2) for states (E, T, N, n), got {tuple(goals.shape)} for "
            f"{tuple(states.shape)}"
        )
    final = states[:, -1][..., list(position)]
    return torch.linalg.vector_norm(final - goals.to(final), dim=-1) < threshold


def goal_reach_rate(
    states: Tensor, goals: Tensor, threshold: float, position: Position = (0, 1)
) -> Tensor:
    """Fraction (0-d) of agents, over all episodes, that end within ``threshold`` of
    their goals."""
    return goal_reached(states, goals, threshold, position).to(states.dtype).mean()


# ---- distributions --------------------------------------------------------------------
def wasserstein_1(a: Tensor, b: Tensor) -> Tensor:
    """Wasserstein-1 distance (0-d) between the empirical distributions of samples a (S,)
    and b (S',): the integral of |F_a(x) - F_b(x)| over x, exact for step CDFs."""
    a, b = a.flatten(), b.flatten()
    if a.numel() == 0 or b.numel() == 0:
        raise ShapeError("the Wasserstein distance needs at least one sample on each side")
    sa, sb = torch.sort(a).values, torch.sort(b.to(a)).values
    x = torch.sort(torch.cat([sa, sb])).values
    left = x[:-1]
    Fa = torch.searchsorted(sa, left, right=True).to(a.dtype) / sa.numel()
    Fb = torch.searchsorted(sb, left, right=True).to(a.dtype) / sb.numel()
    return ((Fa - Fb).abs() * (x[1:] - left)).sum()


@dataclass(frozen=True)
class Histogram:
    """Two distributions on the same bins.

    Attributes:
        edges: (bins + 1,) bin edges.
        predicted: (bins,) fraction of the predicted samples per bin.
        data: (bins,) fraction of the data's samples per bin.
    """

    edges: Tensor
    predicted: Tensor
    data: Tensor


def histogram_pair(
    predicted: Tensor, data: Tensor, bins: int = 20, limits: tuple[float, float] | None = None
) -> Histogram:
    """Histograms of predicted and data samples on common bins over ``limits`` (default:
    spanning both); each counts fractions of its samples (values outside are not counted)."""
    p, d = predicted.flatten().double(), data.flatten().double()
    if p.numel() == 0 or d.numel() == 0:
        raise ShapeError("histograms need at least one sample on each side")
    if limits is None:
        both = torch.cat([p, d])
        lo, hi = float(both.min()), float(both.max())
        limits = (lo, hi if hi > lo else lo + 1.0)
    edges = torch.linspace(limits[0], limits[1], bins + 1, dtype=torch.float64)

    def frac(v: Tensor) -> Tensor:
        return torch.histogram(v, bins=edges).hist / v.numel()

    return Histogram(edges=edges, predicted=frac(p), data=frac(d))


# ---- embeddings -----------------------------------------------------------------------
@dataclass(frozen=True)
class LinearProbe:
    """A least-squares probe y = x W + b and its held-out score.

    Attributes:
        weight: (d, k) coefficients W.
        bias: (k,) intercept b.
        r2: (k,) R^2 per target dimension on the scored set (NaN where the scored
            targets do not vary).
        mean_r2: mean of the defined entries of ``r2`` (0-d).
    """

    weight: Tensor
    bias: Tensor
    r2: Tensor
    mean_r2: Tensor

    def predict(self, x: Tensor) -> Tensor:
        """Probe outputs (S, k) for inputs (S, d) (leading axes are flattened)."""
        return x.reshape(-1, self.weight.shape[0]).to(self.weight) @ self.weight + self.bias


def r2_score(predicted: Tensor, target: Tensor) -> Tensor:
    """Coefficient of determination (k,) per column of (S, k) predictions and targets,
    1 - sum (y - y_hat)^2 / sum (y - mean y)^2; NaN for a constant column."""
    if predicted.shape != target.shape or target.ndim != 2:
        raise ShapeError(
            f"predicted and target must be (S, k) of one shape, got {tuple(predicted.shape)} "
            f"and {tuple(target.shape)}"
        )
    res = ((target - predicted) ** 2).sum(0)
    tot = ((target - target.mean(0)) ** 2).sum(0)
    scale = torch.clamp(target.abs().amax(0), min=1.0)
    const = tot <= (1e-12 * scale) ** 2 * target.shape[0]  # zero up to rounding
    return torch.where(const, torch.full_like(tot, float("nan")), 1.0 - res / tot)


def linear_probe(
    train_x: Tensor,
    train_y: Tensor,
    test_x: Tensor,
    test_y: Tensor,
    ridge: float = 0.0,
) -> LinearProbe:
    """Fit y = x W + b by least squares on (train_x, train_y) and score it by R^2 on
    (test_x, test_y).

    Inputs are (S, d) and targets (S, k); any leading axes, e.g. embeddings (E, N, d)
    against private parameters (E, N, k), are flattened. The intercept is not
    penalised: W solves the centred problem, min ||Xc W - Yc||^2 + ridge ||W||^2 (the
    minimum-norm solution where Xc is rank deficient and ridge = 0), b = mean y - mean x W.
    """
    d, k = train_x.shape[-1], train_y.shape[-1]
    X = train_x.reshape(-1, d).double()
    Y = train_y.reshape(-1, k).double().to(X.device)
    Xt = test_x.reshape(-1, d).double().to(X.device)
    Yt = test_y.reshape(-1, k).double().to(X.device)
    if X.shape[0] != Y.shape[0] or Xt.shape[0] != Yt.shape[0]:
        raise ShapeError(
            f"inputs and targets disagree on the sample count: {X.shape[0]} vs {Y.shape[0]} "
            f"(fit), {Xt.shape[0]} vs {Yt.shape[0]} (score)"
        )
    if X.shape[0] < 2 or Xt.shape[0] < 2:
        raise ShapeError("a linear probe needs at least 2 samples to fit and 2 to score")
    if not (torch.isfinite(X).all() and torch.isfinite(Y).all()):
        raise ShapeError("linear probe inputs contain NaN or inf")
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    if ridge > 0:
        A = Xc.T @ Xc + ridge * torch.eye(d, dtype=X.dtype, device=X.device)
        W = torch.linalg.solve(A, Xc.T @ Yc)
    else:
        # SVD-based pseudo-inverse: the minimum-norm least-squares solution.
        W = torch.linalg.pinv(Xc, rtol=1e-10) @ Yc
    b = my - mx @ W
    r2 = r2_score(Xt @ W + b, Yt)
    defined = r2[~torch.isnan(r2)]
    mean = defined.mean() if defined.numel() else r2.new_tensor(float("nan"))
    return LinearProbe(weight=W, bias=b, r2=r2, mean_r2=mean)


def cosine_similarity(a: Tensor, b: Tensor) -> Tensor:
    """Cosine similarity (...) of vectors along the last axis, e.g. recovered against true
    cost weights (B, N, K) -> (B, N) (the weights' scale is not identifiable)."""
    a, b = torch.broadcast_tensors(a, b.to(a))
    den = torch.linalg.vector_norm(a, dim=-1) * torch.linalg.vector_norm(b, dim=-1)
    return (a * b).sum(-1) / torch.clamp(den, min=torch.finfo(a.dtype).tiny)
