"""The "guided" step of guided cost learning (issue 12, part 2): the policy network
trained to imitate the learned game's ECE policy, a fast amortised policy.

Teacher: the learned game (:class:`madg.learn.game_train.GameModel`) solved by madg's
iLQ solver from each training episode's x_0 with that episode's learned embeddings.
Its ECE policy is Gaussian around the affine feedback law of the last LQ expansion,

    u_t(x) = u_bar_t - P_t (x - x_bar_t)          (the mean; MaxEnt-MADG Sec. IV),

so labels are taken on the equilibrium path and on states perturbed around it
(``perturbation`` x the per-coordinate state scale), which teaches the student the
feedback and not only the nominal controls (a DART-style noise injection; without it a
rolled-out student drifts off the path it was fitted on).

Student: madg's ego-centric :class:`madg.learn.networks.EgoPolicy` (shared by all
agents, pooling over the others, so any N) of the normalised state, the time to go
(the ECE policy of a finite-horizon game is time-varying) and the embedding, regressed
on the teacher's mean in normalised control units. :class:`GuidedPredictor` fits the new
agents' embeddings as :class:`madg.learn.game_predictor.GamePredictor` does and rolls the
student out through the game's dynamics instead of solving the game.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError
from madg.evaluate.protocol import PredictionInfo
from madg.learn.game_predictor import GamePredictor
from madg.learn.game_train import GameModel
from madg.learn.networks import EgoPolicy, relative_states
from madg.solve.ilq import SolverSettings, solve_game


@dataclass(frozen=True)
class GuidedSettings:
    """Settings of :func:`train_guided_policy`."""

    steps: int = 1500
    """Adam steps of the regression."""
    batch_size: int = 512
    """Labelled (state, step) samples per Adam step."""
    lr: float = 3e-3
    """Adam learning rate (cosine-decayed to 10 %)."""
    hidden: int = 64
    """Hidden width of the policy network."""
    layers: int = 2
    """Hidden layers of the policy network's head."""
    perturbation: float = 0.2
    """Standard deviation of the state perturbations around the equilibrium path, in
    units of the data's per-coordinate state scale (0: the path only)."""
    copies: int = 4
    """Perturbed copies of every equilibrium state (besides the state itself)."""
    seed: int = 0
    """Seed of the initialisation, the perturbations and the batches."""
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(max_iterations=30, tolerance=1e-3))
    """Settings of the teacher's solves."""


class GuidedPolicy(nn.Module):
    """The amortised policy u_i = pi(x_i, {x_j - x_i}, e_i, time to go), all agents at
    once, in the learned game's physical units."""

    def __init__(self, model: GameModel, horizon: int, hidden: int, layers: int) -> None:
        super().__init__()
        spec = model.cost.spec
        self.horizon = horizon
        self.state_mean = model.cost.state_mean.detach().clone()
        self.state_std = model.cost.state_std.detach().clone()
        self.rel_std = model.cost.rel_std.detach().clone()
        self.control_std = model.cost.control_std.detach().clone()
        # the time to go enters as one more coordinate of the ego state
        self.net = EgoPolicy(spec.state_dim + 1, model.control_dim, spec.embedding_dim,
                             hidden, layers, "silu", False, "mean")

    def normalised(self, x: Tensor, e: Tensor, to_go: Tensor) -> Tensor:
        """Controls (B, N, m) in normalised units at joint states x (B, N, n),
        embeddings e (B, N, d), steps to go (B,)."""
        N = x.shape[-2]
        s = (x - self.state_mean) / self.state_std
        tau = (to_go.to(x) / self.horizon).reshape(-1, 1, 1).expand(-1, N, 1)
        rel = relative_states(x) / self.rel_std
        rel = torch.cat([rel, torch.zeros_like(rel[..., :1])], dim=-1)
        return self.net(torch.cat([s, tau], dim=-1), rel, e)

    def forward(self, x: Tensor, e: Tensor, to_go: Tensor) -> Tensor:
        return self.normalised(x, e, to_go) * self.control_std

    @torch.no_grad()
    def rollout(self, model: GameModel, x0: Tensor, e: Tensor, steps: int) -> Tensor:
        """States (B, steps, N, n) after x0 (B, N, n) under the policy and the game's
        dynamics, the game ending ``steps`` steps after x0."""
        x = x0.to(self.state_mean)
        e = e.to(x)
        out = []
        for t in range(steps):
            to_go = torch.full((x.shape[0],), steps - t, dtype=x.dtype, device=x.device)
            x = model.dynamics(x, self(x, e, to_go))
            out.append(x)
        return torch.stack(out, dim=1)


@dataclass
class GuidedResult:
    """The trained policy and its regression losses (normalised units, per Adam step)."""

    policy: GuidedPolicy
    losses: list[float]
    teacher_not_converged: int
    seconds: float


def teacher_labels(model: GameModel, data: Dataset, settings: GuidedSettings,
                   split: str = "train") -> tuple[Tensor, Tensor, Tensor, Tensor, int]:
    """States (S, N, n), embeddings (S, N, d), steps to go (S,) and the ECE mean
    controls (S, N, m) of the learned game's policy, on its equilibrium paths from the
    ``split`` episodes' starts and around them; and the count of unconverged solves."""
    train = data.split_subset(split) if split != "all" else data
    E, T, N, n = train.num_episodes, train.horizon, train.num_agents, train.state_dim
    if model.embeddings.shape[:2] != (E, N):
        raise DataError(f"the model's embeddings {tuple(model.embeddings.shape[:2])} are "
                        f"not those of this data's {split} split ({E} episodes, {N} agents)")
    if model.cost.spec.anchored:
        raise DataError("the guided policy does not take the agents' first states: train "
                        "it on a model without anchored")
    goals = (train.params["goal"].float().to(model.device)
             if model.cost.spec.goal_conditioned else None)
    game = model.game(model.embeddings, T, goals)
    x0 = train.states[:, 0].reshape(E, N * n).to(model.device, torch.float64)
    sol = solve_game(game, x0, settings.solver)
    xb = sol.states[:, :T].float()  # (E, T, N n)
    ub = sol.controls.float()  # (E, T, M)
    P = sol.gains.float()  # (E, T, M, N n)
    g = torch.Generator().manual_seed(settings.seed)
    scale = model.cost.state_std.repeat(N).float()
    xs, us = [xb], [ub]
    for _ in range(settings.copies if settings.perturbation > 0 else 0):
        dx = settings.perturbation * scale * torch.randn(xb.shape, generator=g,
                                                         dtype=xb.dtype).to(xb.device)
        xs.append(xb + dx)
        us.append(ub - (P @ dx.unsqueeze(-1)).squeeze(-1))
    C = len(xs)
    x = torch.stack(xs).reshape(C * E * T, N, n)
    u = torch.stack(us).reshape(C * E * T, N, -1)
    e = model.embeddings.float().unsqueeze(1).expand(E, T, N, -1).reshape(1, E * T, N, -1)
    e = e.expand(C, -1, -1, -1).reshape(C * E * T, N, -1)
    to_go = (T - torch.arange(T, device=x.device)).to(x.dtype).repeat(C * E)
    return x, e, to_go, u, int((~sol.converged).sum())


def train_guided_policy(model: GameModel, data: Dataset,
                        settings: GuidedSettings | None = None,
                        split: str = "train") -> GuidedResult:
    """Train the amortised policy on the learned game's ECE policy; same seed, same
    numbers."""
    s = settings or GuidedSettings()
    start = time.perf_counter()
    x, e, to_go, u, bad = teacher_labels(model, data, s, split)
    with torch.random.fork_rng():
        torch.manual_seed(s.seed)
        policy = GuidedPolicy(model, data.horizon, s.hidden, s.layers).float()
    policy = policy.to(x.device)
    target = u / policy.control_std
    opt = torch.optim.Adam(policy.parameters(), lr=s.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(s.steps, 1), eta_min=0.1 * s.lr)
    g = torch.Generator().manual_seed(s.seed + 1)
    losses = []
    for _ in range(s.steps):
        idx = torch.randint(0, x.shape[0], (min(s.batch_size, x.shape[0]),),
                            generator=g).to(x.device)
        loss = ((policy.normalised(x[idx], e[idx], to_go[idx]) - target[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return GuidedResult(policy=policy, losses=losses, teacher_not_converged=bad,
                        seconds=time.perf_counter() - start)


class GuidedPredictor:
    """Protocol predictor: the new agents' embeddings fitted as by ``GamePredictor``,
    then the amortised policy rolled out from x_k (no game solve)."""

    def __init__(self, model: GameModel, policy: GuidedPolicy,
                 fitter: GamePredictor | None = None) -> None:
        if model.cost.spec.goal_conditioned or model.cost.spec.anchored:
            raise DataError("the guided policy does not take goals or first states: train "
                            "it on a model without goal_conditioned or anchored")
        self.model, self.policy = model, policy
        self.fitter = fitter or GamePredictor(model)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        dev = self.model.device
        if info.controls is not None:
            info = replace(info, controls=info.controls.to(dev))
        obs = observed.to(dev)
        e = self.fitter.fit_embeddings(obs, info, None)
        pred = self.policy.rollout(self.model, obs[:, -1], e, info.steps)
        return pred.to(device=observed.device, dtype=observed.dtype)
