"""A standard learned multi-agent forecaster: a GRU encoder-decoder over all agents'
observed histories with social pooling, predicting future displacements directly.

This is the kind of model trajectory-prediction papers compare with (Social GAN's
generator without the noise and discriminator, Gupta et al. 2018; Alahi et al. 2016
for the pooling idea): the encoder of :mod:`scene_encoder` (a GRU over each agent's
positions and velocities of steps 0..k, max-pooled messages from the other agents)
gives each agent a context c_i; a GRU decoder started from tanh(W c_i) (plus a learned
mode embedding) is fed its own previous displacement and c_i, and emits the next
displacement Δp_s; the predicted positions are p_k + cumsum(Δp). Loss: the ADE of the
predicted positions (the metric itself). Deterministic.

With ``modes`` K > 1 it predicts K joint futures (one mode index for the whole scene)
trained winner-takes-all (the loss of the mode with the lowest scene ADE only) plus a
cross-entropy on which mode wins, whose logits rank the modes: ``__call__`` returns the
top-ranked mode, ``sample(observed, info, S)`` the S best-ranked (for min-ADE_S /
min-FDE_S of :mod:`madg.evaluate.sampling`).

Trained on the train split at the evaluation's k (``ForecasterSettings.observed``),
early-stopped on the validation ADE at that k; random rotations of training scenes
about the origin (see :mod:`scene_encoder`). Defaults were tuned on the crossing
data set of generator seed 7 (not the study's seed 0), train/val splits only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, InvalidValueError, ShapeError
from madg.evaluate.baselines.scene_encoder import (
    LearnedBaselineSettings,
    Scales,
    SceneEncoder,
    TrainingHistory,
    complete_states,
    planar_velocity,
    rotate_states,
    train_early_stopped,
)
from madg.evaluate.protocol import PredictionInfo, check_observed


@dataclass(frozen=True)
class ForecasterSettings(LearnedBaselineSettings):
    """Settings of :func:`train_forecaster` (the shared ones: :class:`LearnedBaselineSettings`;
    k: the model observes steps 0..k and learns steps k+1..T)."""

    modes: int = 1
    """K: joint futures predicted (1: deterministic; > 1 winner-takes-all)."""
    mode_weight: float = 0.1
    """Weight of the cross-entropy that ranks the modes (K > 1)."""
    epochs: int = 60
    """Most training epochs (passes over the training episodes)."""
    patience: int = 20
    """Stop after this many epochs without a better validation ADE (the 49 validation
    episodes of the crossing make the ADE noisy: patience 10 stopped seeds 1 and 2 at
    epochs 22-24, 0.03-0.04 m worse than seed 0's 60 epochs)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.modes < 1:
            raise InvalidValueError(f"modes must be >= 1, got {self.modes}")


class SocialForecaster(nn.Module):
    """Encoder-decoder: ``forward(positions, velocities (B, k+1, N, 2), steps)`` gives
    displacements (B, K, steps, N, 2) and scene mode logits (B, K)."""

    def __init__(self, num_agents: int, scales: Scales, dt: float, hidden: int = 64,
                 pool: int = 64, modes: int = 1) -> None:
        super().__init__()
        self.encoder = SceneEncoder(num_agents, scales, hidden, pool)
        c = self.encoder.context_size
        self.modes = modes
        self.step_scale = scales.velocity * dt
        self.init = nn.Linear(c, hidden)
        self.mode_embedding = nn.Embedding(modes, hidden)
        self.decoder = nn.GRUCell(2 + c, hidden)
        self.out = nn.Linear(hidden, 2)
        self.score = nn.Linear(c, modes)

    def forward(self, positions: Tensor, velocities: Tensor, steps: int
                ) -> tuple[Tensor, Tensor]:
        B, _, N, _ = positions.shape
        K = self.modes
        ctx, _ = self.encoder(positions, velocities)
        c = ctx[:, -1]  # (B, N, C)
        logits = self.score(c).sum(1)  # (B, K): one mode for the scene
        h = torch.tanh(self.init(c)).unsqueeze(1) + self.mode_embedding.weight[:, None]
        h = h.reshape(B * K * N, -1)  # rows (b, mode, agent)
        c_rep = c.unsqueeze(1).expand(-1, K, -1, -1).reshape(B * K * N, -1)
        prev = (positions[:, -1] - positions[:, -2]) / self.step_scale  # (B, N, 2)
        prev = prev.unsqueeze(1).expand(-1, K, -1, -1).reshape(B * K * N, 2)
        out = []
        for _ in range(steps):
            h = self.decoder(torch.cat([prev, c_rep], dim=-1), h)
            prev = self.out(h)
            out.append(prev)
        d = torch.stack(out, dim=1) * self.step_scale  # (B K N, steps, 2)
        return d.reshape(B, K, N, steps, 2).transpose(2, 3), logits


@dataclass(frozen=True)
class Forecaster:
    """A trained forecaster; calling it is the protocol's predictor.

    Attributes:
        network: the encoder-decoder (float32, eval mode).
        dynamics: the data's dynamics name (velocity inputs and state completion).
        dt: time step (s).
        num_agents: N it was trained for.
        settings: its training settings.
        history: the training run (losses, validation ADE, best epoch, seconds).
    """

    network: SocialForecaster
    dynamics: str
    dt: float
    num_agents: int
    settings: ForecasterSettings
    history: TrainingHistory

    @torch.no_grad()
    def modes(self, observed: Tensor, steps: int) -> tuple[Tensor, Tensor]:
        """Predicted positions (E, K, steps, N, 2) of every mode, ranked best first, and
        the modes' probabilities (E, K), from observed states (E, k+1, N, n)."""
        if observed.ndim != 4 or observed.shape[2] != self.num_agents:
            raise ShapeError(f"the forecaster was trained for {self.num_agents} agents; got "
                             f"observed states {tuple(observed.shape)}")
        p = next(self.network.parameters())
        obs = observed.to(p)
        v = planar_velocity(obs, self.dynamics, self.dt)
        d, logits = self.network(obs[..., :2], v, steps)
        pos = obs[:, -1, None, None, :, :2] + d.cumsum(2)
        order = logits.argsort(dim=1, descending=True)
        pos = torch.gather(pos, 1, order[:, :, None, None, None].expand_as(pos))
        prob = torch.gather(logits.softmax(1), 1, order)
        return pos.to(observed.dtype), prob.to(observed.dtype)

    def sample(self, observed: Tensor, info: PredictionInfo, samples: int) -> Tensor:
        """The ``samples`` best-ranked modes as states (E, S, T-k, N, n) (S <= K)."""
        if not 1 <= samples <= self.settings.modes:
            raise InvalidValueError(f"the forecaster has {self.settings.modes} modes; asked for "
                             f"{samples} samples")
        pos, _ = self.modes(observed, info.steps)
        last = observed[:, -1]
        return torch.stack([complete_states(last, pos[:, s], self.dt, self.dynamics)
                            for s in range(samples)], dim=1)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        return self.sample(observed, info, 1)[:, 0]


def forecast_loss(network: SocialForecaster, states: Tensor, observed: int,
                  mode_weight: float, dynamics: str, dt: float) -> Tensor:
    """Winner-takes-all ADE (+ mode cross-entropy) of episodes' states (B, T+1, N, n)
    observed up to step k = ``observed`` (plain ADE for one mode)."""
    obs = states[:, : observed + 1]
    target = states[:, observed + 1 :, :, :2]  # (B, steps, N, 2)
    v = planar_velocity(obs, dynamics, dt)
    d, logits = network(obs[..., :2], v, target.shape[1])
    pos = obs[:, -1, None, None, :, :2] + d.cumsum(2)  # (B, K, steps, N, 2)
    err = (pos - target.unsqueeze(1)).pow(2).sum(-1).add(1e-9).sqrt()  # (B, K, steps, N)
    scene = err.mean(dim=(2, 3))  # (B, K)
    best, winner = scene.min(dim=1)
    loss = best.mean()
    if network.modes > 1 and mode_weight > 0:
        loss = loss + mode_weight * nn.functional.cross_entropy(logits, winner)
    return loss


def train_forecaster(data: Dataset, settings: ForecasterSettings | None = None,
                     progress: bool = False) -> Forecaster:
    """Fit the forecaster on the train split of ``data``, early-stopped on the
    validation split's ADE at k = ``settings.observed``; deterministic for a seed."""
    settings = settings or ForecasterSettings()
    check_observed(settings.observed, data.horizon)
    if data.horizon - settings.observed < 1:
        raise DataError("nothing to predict after the observed steps")
    train, val = data.split_subset("train"), data.split_subset("val")
    if train.num_episodes == 0 or val.num_episodes == 0:
        raise DataError(f"the forecaster needs train and val episodes; got "
                        f"{train.num_episodes} and {val.num_episodes} (`madg import --split` "
                        "sets the fractions)")
    states = train.states.float()
    val_states = val.states.float()
    k = settings.observed
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        net = SocialForecaster(data.num_agents, Scales.fit(train), float(data.dt),
                               settings.hidden, settings.pool, settings.modes)
    gen = torch.Generator().manual_seed(settings.seed + 1)
    dyn, dt = data.dynamics, float(data.dt)

    def step(index: Tensor) -> Tensor:
        x = states[index]
        if settings.rotate:
            angle = 2 * torch.pi * torch.rand(x.shape[0], generator=gen)
            x = rotate_states(x, angle, dyn, net.encoder.origin)
        return forecast_loss(net, x, k, settings.mode_weight, dyn, dt)

    def validate() -> float:
        with torch.no_grad():
            obs = val_states[:, : k + 1]
            v = planar_velocity(obs, dyn, dt)
            d, logits = net(obs[..., :2], v, data.horizon - k)
            top = logits.argmax(1)
            pos = obs[:, -1, None, :, :2] + d[torch.arange(d.shape[0]), top].cumsum(1)
            return float((pos - val_states[:, k + 1 :, :, :2]).norm(dim=-1).mean())

    history = train_early_stopped(
        net, step, validate, train.num_episodes, settings.epochs, settings.patience,
        settings.batch_size, settings.lr, settings.weight_decay, settings.seed, progress,
        description="forecaster")
    return Forecaster(network=net, dynamics=data.dynamics, dt=float(data.dt),
                      num_agents=data.num_agents, settings=settings, history=history)
