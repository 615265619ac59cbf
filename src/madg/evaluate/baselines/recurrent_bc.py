"""Recurrent behaviour cloning: a policy that encodes the whole observed prefix of all
agents and outputs each agent's control, rolled out through the known dynamics.

The policy is the scene encoder of :mod:`scene_encoder` (a GRU over each agent's
positions and velocities since step 0, max-pooled messages from the other agents)
followed by an MLP head: u_t^i = head(c_t^i). It is trained by teacher forcing on whole
training episodes (every step t of every agent, the mean squared error of the
standardised controls), where the targets are the data's controls, or the controls
that reproduce the recorded next states (exact inversion, :func:`invert_controls`).
Where the dynamics are unknown the policy outputs the state increment x_{t+1} - x_t
instead and the rollout adds it up. Predictions roll the policy out from step k in
closed loop: the GRU continues from its state after the observed steps, fed the
policy's own rolled-out states.

Unlike the MLP baseline (:mod:`behaviour_cloning`, last 4 states) it sees the whole
prefix, and it is early-stopped on the validation split's rollout ADE at the
evaluation's k, as madg's model is. Random rotations of training scenes about the
origin (augmentation, see :mod:`scene_encoder`). Defaults were tuned on the crossing
data set of generator seed 7 (not the study's seed 0), train/val splits only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, ShapeError
from madg.evaluate.baselines.scene_encoder import (
    LearnedBaselineSettings,
    Scales,
    SceneEncoder,
    TrainingHistory,
    mlp,
    planar_velocity,
    rotate_controls,
    rotate_states,
    train_early_stopped,
)
from madg.evaluate.protocol import PredictionInfo, check_observed
from madg.game.dynamics import DYNAMICS, dynamics_by_name, invert_controls


@dataclass(frozen=True)
class RecurrentBCSettings(LearnedBaselineSettings):
    """Settings of :func:`train_recurrent_bc` (the shared ones:
    :class:`LearnedBaselineSettings`; every step of each episode of a batch is a
    sample)."""

    head: tuple[int, ...] = (64,)
    """Hidden widths of the control head."""
    rollout_weight: float = 1.0
    """Weight of a multi-step loss: the ADE (m) of the policy's own closed-loop rollout
    from step k through the dynamics (differentiable), beside the control loss (0: pure
    behaviour cloning by teacher forcing, which compounds its errors: validation ADE
    0.47 against 0.41 with the rollout loss after 25 epochs on crossing seed 7)."""
    rollout_horizon: int | None = None
    """Steps of that rollout (None: to the end of the episode)."""


class RecurrentPolicy(nn.Module):
    """``forward(positions, velocities (B, L, N, 2), hidden)``: standardised controls
    (B, L, N, m) of every step and the encoder's hidden state."""

    target_scale: Tensor

    def __init__(self, num_agents: int, scales: Scales, target_scale: Tensor,
                 hidden: int = 64, pool: int = 64, head: tuple[int, ...] = (64,)) -> None:
        super().__init__()
        self.encoder = SceneEncoder(num_agents, scales, hidden, pool)
        self.head = mlp(self.encoder.context_size, head, int(target_scale.numel()))
        self.register_buffer("target_scale", target_scale)

    def forward(self, positions: Tensor, velocities: Tensor, hidden: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        ctx, hidden = self.encoder(positions, velocities, hidden)
        return self.head(ctx), hidden


def policy_targets(data: Dataset) -> Tensor:
    """Targets (E, T, N, m) of every step: with known dynamics the data's controls, else
    their exact inverse controls; with unknown dynamics the state increments x_{t+1} -
    x_t, recorded controls or not (without a model the rollout steps by increments)."""
    if data.dynamics not in DYNAMICS:
        return data.states[:, 1:] - data.states[:, :-1]
    if data.controls is not None:
        return data.controls
    u = invert_controls(data.states, data.dynamics, data.dt)
    return u if u is not None else data.states[:, 1:] - data.states[:, :-1]


@dataclass(frozen=True)
class RecurrentBC:
    """A trained recurrent policy; calling it is the protocol's predictor.

    Attributes:
        network: the policy (float32, eval mode).
        dynamics: the dynamics the rollouts step through ("unknown": increments).
        dt: time step (s).
        num_agents: N it was trained for.
        settings: its training settings.
        history: the training run (losses, validation ADE, best epoch, seconds).
    """

    network: RecurrentPolicy
    dynamics: str
    dt: float
    num_agents: int
    settings: RecurrentBCSettings
    history: TrainingHistory

    @torch.no_grad()
    def rollout(self, observed: Tensor, steps: int) -> Tensor:
        """States (E, steps, N, n) after observed states (E, k+1, N, n)."""
        if observed.ndim != 4 or observed.shape[2] != self.num_agents:
            raise ShapeError(f"the policy was trained for {self.num_agents} agents; got "
                             f"observed states {tuple(observed.shape)}")
        p = next(self.network.parameters())
        out = closed_loop(self.network, observed.to(p), steps, self.dynamics, self.dt)
        return out.to(observed.dtype)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        if self.dynamics not in DYNAMICS and observed.shape[1] < 2:
            raise ShapeError("unknown dynamics need two observed steps for a velocity")
        return self.rollout(observed, info.steps)


def closed_loop(network: RecurrentPolicy, observed: Tensor, steps: int, dynamics: str,
                dt: float) -> Tensor:
    """The policy's closed-loop rollout: states (E, steps, N, n) after observed states
    (E, k+1, N, n) (differentiable; the GRU continues from the observed prefix)."""
    v = planar_velocity(observed, dynamics, dt)
    u, hidden = network(observed[..., :2], v, None)
    return continue_rollout(network, observed[:, -1], u[:, -1], hidden, steps, dynamics, dt)


def continue_rollout(network: RecurrentPolicy, x: Tensor, u: Tensor, hidden: Tensor,
                     steps: int, dynamics: str, dt: float) -> Tensor:
    """States (E, steps, N, n) after state x (E, N, n), given the policy's standardised
    output u (E, N, m) at x and the encoder's hidden state after it."""
    f = dynamics_by_name(dynamics, dt) if dynamics in DYNAMICS else None
    scale = network.target_scale
    out = []
    for s in range(steps):
        step = u * scale
        prev, x = x, (f(x, step) if f is not None else x + step)
        out.append(x)
        if s + 1 < steps:
            # The pair (prev, x) gives the backward-difference velocity of unknown
            # dynamics; known dynamics read it from x alone.
            pair = torch.stack([prev, x], dim=1)
            v = planar_velocity(pair, dynamics, dt)[:, 1:]
            out_u, hidden = network(pair[:, 1:, :, :2], v, hidden)
            u = out_u[:, -1]
    return torch.stack(out, dim=1)


def train_recurrent_bc(data: Dataset, settings: RecurrentBCSettings | None = None,
                       progress: bool = False) -> RecurrentBC:
    """Fit the recurrent policy on the train split of ``data``, early-stopped on the
    validation split's rollout ADE at k = ``settings.observed``; deterministic for a
    seed."""
    settings = settings or RecurrentBCSettings()
    check_observed(settings.observed, data.horizon)
    train, val = data.split_subset("train"), data.split_subset("val")
    if train.num_episodes == 0 or val.num_episodes == 0:
        raise DataError(f"recurrent behaviour cloning needs train and val episodes; got "
                        f"{train.num_episodes} and {val.num_episodes} (`madg import --split` "
                        "sets the fractions)")
    states = train.states.float()
    targets = policy_targets(train).float()
    scale = targets.pow(2).flatten(0, 2).mean(0).sqrt().clamp(min=1e-6)  # (m,) RMS
    dyn, dt, k = data.dynamics, float(data.dt), settings.observed
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        net = RecurrentPolicy(data.num_agents, Scales.fit(train), scale, settings.hidden,
                              settings.pool, settings.head)
    gen = torch.Generator().manual_seed(settings.seed + 1)
    horizon = min(settings.rollout_horizon or data.horizon - k, data.horizon - k)
    val_obs = val.states[:, : k + 1].float()
    val_target = val.states[:, k + 1 :, :, :2].float()

    def step(index: Tensor) -> Tensor:
        x, u = states[index], targets[index]
        if settings.rotate:
            angle = 2 * torch.pi * torch.rand(x.shape[0], generator=gen)
            x = rotate_states(x, angle, dyn, net.encoder.origin)
            u = rotate_controls(u, angle, dyn)
        xs = x[:, :-1]
        pos, vel = xs[..., :2], planar_velocity(xs, dyn, dt)
        # Steps 0..k once, shared by the teacher-forced pass and the rollout from k.
        head, hidden_k = net(pos[:, : k + 1], vel[:, : k + 1])
        parts = [head]
        if k + 1 < xs.shape[1]:
            parts.append(net(pos[:, k + 1 :], vel[:, k + 1 :], hidden_k)[0])
        loss = (torch.cat(parts, dim=1) - u / scale).pow(2).mean()
        if settings.rollout_weight > 0:
            roll = continue_rollout(net, x[:, k], head[:, -1], hidden_k, horizon, dyn,
                                    dt)[..., :2]
            err = (roll - x[:, k + 1 : k + 1 + horizon, :, :2]).pow(2).sum(-1)
            loss = loss + settings.rollout_weight * err.add(1e-9).sqrt().mean()
        return loss

    def validate() -> float:
        with torch.no_grad():
            pred = closed_loop(net, val_obs, data.horizon - k, dyn, dt)
        return float((pred[..., :2] - val_target).norm(dim=-1).mean())

    history = train_early_stopped(
        net, step, validate, train.num_episodes, settings.epochs, settings.patience,
        settings.batch_size, settings.lr, settings.weight_decay, settings.seed, progress,
        description="recurrent behaviour cloning")
    return RecurrentBC(network=net, dynamics=dyn, dt=dt, num_agents=data.num_agents,
                       settings=settings, history=history)
