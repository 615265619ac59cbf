"""The scene encoder shared by the learned baselines (recurrent behaviour cloning and
the social forecaster), and their common training loop.

Per agent and step the input is its planar position, taken from the data set's origin
(:class:`Scales`), and its planar velocity (the dynamics model's own where the dynamics
are known, else the backward difference of positions), each divided by one isotropic
scale fitted on the training episodes, so a rotation of the scene about the origin
rotates the inputs. A GRU shared by all agents runs over each agent's whole
history; at every step an interaction module in the style of Social GAN's pooling
(Gupta et al. 2018, Sec. 3.2) maps, for every other agent j, its hidden state and its
position and velocity relative to the ego agent i through an MLP and max-pools over
j != i (invariant to the order of the other agents). The context of agent i is
[h_i, pool_i, onehot(i)] (agents of a scenario may play different roles).

Positions are kept in the data set's frame, not each scene's (the crossing's geometry
makes the start position tell the goal); rotation invariance is learned from random
rotations of whole training scenes about the origin (:func:`rotate_states`, on by
default), which is sound for the built-in scenarios, whose geometry is
rotation-symmetric about (0, 0). The origin is (0, 0) for data of a built-in scenario
(its scenes are centred there by construction) and the training positions' centroid
otherwise: a user's data in a map frame, hundreds of metres from (0, 0), would
otherwise reach the encoder as nearly constant inputs and be rotated about a far point
(measured on crossing episodes rotated and moved by (250, -120) m: the forecaster's ADE
0.347 -> 0.477 m and recurrent BC's 0.608 -> 1.192 m with the origin at (0, 0);
BENCHMARKS.md, twenty-third session).

:func:`train_early_stopped` is the loop both baselines use: epochs over shuffled
training episodes, the validation ADE after each, the best epoch's weights kept, and
a stop after ``patience`` epochs without improvement (as madg's model is trained).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import InvalidValueError
from madg.game.dynamics import DYNAMICS, dynamics_by_name


def planar_velocity(states: Tensor, dynamics: str, dt: float) -> Tensor:
    """Planar velocities (..., L, N, 2) of states (..., L, N, n): the model's own where
    the dynamics are known, else backward differences of the positions (zero at the
    first step)."""
    if dynamics in DYNAMICS:
        return dynamics_by_name(dynamics, dt).velocity(states)
    p = states[..., :2]
    v = torch.zeros_like(p)
    v[..., 1:, :, :] = (p[..., 1:, :, :] - p[..., :-1, :, :]) / dt
    return v


def rotate_states(states: Tensor, angle: Tensor, dynamics: str,
                  origin: tuple[float, float] = (0.0, 0.0)) -> Tensor:
    """States (B, ..., n) of scenes rotated by ``angle`` (B,) about ``origin``: the
    positions, and the double integrator's velocities or the unicycle's heading."""
    c, s = torch.cos(angle), torch.sin(angle)
    shape = (-1,) + (1,) * (states.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    out = states.clone()

    def rot(i: int, j: int, about: tuple[float, float] = (0.0, 0.0)) -> None:
        x, y = states[..., i], states[..., j]
        if about == (0.0, 0.0):
            out[..., i] = c * x - s * y
            out[..., j] = s * x + c * y
        else:
            x, y = x - about[0], y - about[1]
            out[..., i] = c * x - s * y + about[0]
            out[..., j] = s * x + c * y + about[1]

    rot(0, 1, origin)
    if dynamics == "double_integrator":
        rot(2, 3)
    elif dynamics == "unicycle":
        out[..., 3] = states[..., 3] + angle.reshape(shape)
    return out


def rotate_controls(controls: Tensor, angle: Tensor, dynamics: str) -> Tensor:
    """Controls (B, ..., m) of rotated scenes: the double integrator's accelerations
    rotate, the unicycle's (a, omega) do not; increments (state-sized) rotate as states."""
    if dynamics == "double_integrator":
        c, s = torch.cos(angle), torch.sin(angle)
        shape = (-1,) + (1,) * (controls.ndim - 2)
        c, s = c.reshape(shape), s.reshape(shape)
        x, y = controls[..., 0], controls[..., 1]
        return torch.stack([c * x - s * y, s * x + c * y], dim=-1)
    if dynamics == "unicycle":
        return controls
    return rotate_states(controls, angle, dynamics)


@dataclass(frozen=True)
class Scales:
    """Isotropic input scales fitted on training states.

    Attributes:
        position: RMS distance of the positions from ``origin`` (m).
        velocity: RMS planar speed (m/s).
        origin: the frame's origin (m): (0, 0) for a built-in scenario's data, else the
            training positions' centroid (module docstring).
    """

    position: float
    velocity: float
    origin: tuple[float, float] = (0.0, 0.0)

    @staticmethod
    def fit(data: Dataset) -> Scales:
        from madg.data.scenarios import SCENARIOS

        p = data.states[..., :2]
        v = planar_velocity(data.states, data.dynamics, data.dt)
        o = (p.new_zeros(2) if data.scenario in SCENARIOS
             else p.reshape(-1, 2).mean(0))
        ps = float((p - o).pow(2).sum(-1).mean().sqrt())
        vs = float(v.pow(2).sum(-1).mean().sqrt())
        return Scales(position=max(ps, 1e-6), velocity=max(vs, 1e-6),
                      origin=(float(o[0]), float(o[1])))


class SceneEncoder(nn.Module):
    """GRU over each agent's history with max-pooled interactions (module docstring).

    ``forward(positions (B, L, N, 2), velocities (B, L, N, 2), hidden)`` returns the
    contexts (B, L, N, C) of every step and the GRU's last hidden state (1, B N, H),
    which a later call continues from (for step-by-step rollouts).
    """

    onehot: Tensor
    pairs: Tensor

    def __init__(self, num_agents: int, scales: Scales, hidden: int = 64,
                 pool: int = 64) -> None:
        super().__init__()
        self.num_agents = num_agents
        self.position_scale = scales.position
        self.origin = scales.origin
        self.velocity_scale = scales.velocity
        self.embed = nn.Sequential(nn.Linear(4, hidden), nn.SiLU())
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.message = nn.Sequential(nn.Linear(hidden + 4, pool), nn.SiLU(),
                                     nn.Linear(pool, pool))
        self.hidden_size = hidden
        self.pool_size = pool
        self.register_buffer("onehot", torch.eye(num_agents))
        pairs = [(i, j) for i in range(num_agents) for j in range(num_agents) if j != i]
        self.register_buffer("pairs", torch.tensor(pairs, dtype=torch.long).reshape(-1, 2),
                             persistent=False)

    @property
    def context_size(self) -> int:
        return self.hidden_size + self.pool_size + self.num_agents

    def forward(self, positions: Tensor, velocities: Tensor,
                hidden: Tensor | None = None) -> tuple[Tensor, Tensor]:
        B, L, N, _ = positions.shape
        p = positions
        if self.origin != (0.0, 0.0):  # (the built-in scenarios' inputs, bit for bit)
            p = p - p.new_tensor(self.origin)
        p = p / self.position_scale
        v = velocities / self.velocity_scale
        x = self.embed(torch.cat([p, v], dim=-1))  # (B, L, N, H)
        seq = x.permute(0, 2, 1, 3).reshape(B * N, L, -1)
        out, hidden = self.gru(seq, hidden)
        h = out.reshape(B, N, L, -1).permute(0, 2, 1, 3)  # (B, L, N, H)
        if N > 1:
            # Ordered pairs (i, j != i), ego-major: the messages of agent j to ego i.
            ego, other = self.pairs[:, 0], self.pairs[:, 1]
            rel = torch.cat([p[:, :, other] - p[:, :, ego], v[:, :, other] - v[:, :, ego]],
                            dim=-1)  # (B, L, N (N-1), 4)
            msg = self.message(torch.cat([h[:, :, other], rel], dim=-1))
            pooled = msg.reshape(B, L, N, N - 1, -1).amax(dim=3)  # (B, L, N, P)
        else:
            pooled = h.new_zeros(B, L, N, self.pool_size)
        onehot = self.onehot.to(h).expand(B, L, N, N)
        return torch.cat([h, pooled, onehot], dim=-1), hidden


def mlp(inputs: int, hidden: tuple[int, ...], outputs: int) -> nn.Sequential:
    """An MLP with SiLU activations."""
    layers: list[nn.Module] = []
    d = inputs
    for w in hidden:
        layers += [nn.Linear(d, w), nn.SiLU()]
        d = w
    layers.append(nn.Linear(d, outputs))
    return nn.Sequential(*layers)


def complete_states(last: Tensor, positions: Tensor, dt: float, dynamics: str,
                    after: Tensor | None = None,
                    position: tuple[int, int] = (0, 1)) -> Tensor:
    """States (E, S, N, n) from predicted positions (E, S, N, 2) after the last observed
    state (E, N, n): velocity entries from forward differences as forward Euler has them,
    the last step's towards ``after`` (E, 1, N, 2), the position one step beyond the
    predicted ones (None: the last step repeats the previous one's), other entries held
    (the one state completion of every baseline that predicts positions)."""
    out = last.unsqueeze(1).repeat(1, positions.shape[1], 1, 1)
    out[..., list(position)] = positions
    if after is None:
        after = 2 * positions[:, -1:] - positions[:, -2:-1] if positions.shape[1] > 1 \
            else positions[:, -1:]
    full = torch.cat([positions, after], dim=1)
    delta = full[:, 1:] - full[:, :-1]
    if dynamics == "double_integrator":
        out[..., 2:4] = delta / dt
    elif dynamics == "unicycle":
        speed = torch.linalg.vector_norm(delta, dim=-1) / dt
        angle = torch.atan2(delta[..., 1], delta[..., 0])
        prev = torch.cat([last[:, None, :, 3], angle[:, :-1]], dim=1)
        turn = torch.remainder(angle - prev + math.pi, 2 * math.pi) - math.pi
        turn = torch.where(speed > 1e-9, turn, torch.zeros_like(turn))
        out[..., 2] = speed
        out[..., 3] = last[:, None, :, 3] + torch.cumsum(turn, dim=1)
    return out


# ---- the training loop --------------------------------------------------------------
@dataclass(frozen=True)
class LearnedBaselineSettings:
    """The settings every learned baseline on :class:`SceneEncoder` shares (the
    forecaster's and recurrent behaviour cloning's add their own and their defaults)."""

    observed: int = 10
    """k: the prefix the model observes, of its validation rollouts that early stopping
    watches (the evaluation's k)."""
    hidden: int = 64
    """GRU hidden size."""
    pool: int = 64
    """Size of the pooled interaction message."""
    epochs: int = 30
    """Most training epochs (passes over the training episodes)."""
    patience: int = 8
    """Stop after this many epochs without a better validation ADE."""
    batch_size: int = 64
    """Episodes per Adam step."""
    lr: float = 3e-3
    """Adam learning rate (cosine-decayed over ``epochs`` to 5 % of it)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    rotate: bool = True
    """Rotate each training scene by a random angle about the origin (augmentation)."""
    seed: int = 0
    """Seed of the initialisation, the batches and the rotations."""

    def __post_init__(self) -> None:
        if self.observed < 1 or self.hidden < 1 or self.pool < 1:
            raise InvalidValueError("observed, hidden and pool must be >= 1")
        if self.epochs < 0 or self.patience < 1 or self.batch_size < 1:
            raise InvalidValueError("epochs must be >= 0, patience and batch_size >= 1")


@dataclass(frozen=True)
class TrainingHistory:
    """What a training run did.

    Attributes:
        train_loss: (epochs,) mean training loss per epoch.
        val_ade: (epochs,) validation ADE after each epoch (m).
        best_epoch: the epoch (1-based) whose weights were kept (0: the initial ones).
        best_val_ade: its validation ADE (m).
        seconds: wall-clock training time.
    """

    train_loss: tuple[float, ...]
    val_ade: tuple[float, ...]
    best_epoch: int
    best_val_ade: float
    seconds: float


def train_early_stopped(
    model: nn.Module,
    step: Callable[[Tensor], Tensor],
    validate: Callable[[], float],
    episodes: int,
    epochs: int,
    patience: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    progress: bool = False,
    description: str = "train",
) -> TrainingHistory:
    """Adam over ``epochs`` of shuffled episode batches: ``step(index)`` returns the
    loss of the training episodes ``index``; ``validate()`` the validation ADE after
    each epoch. Keeps the best epoch's weights in ``model`` (in place) and stops after
    ``patience`` epochs without a better validation ADE."""
    start = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1),
                                                       eta_min=0.05 * lr)
    model.eval()
    best = validate()
    best_state = copy.deepcopy(model.state_dict())
    best_epoch, since = 0, 0
    losses: list[float] = []
    vals: list[float] = []
    bar = _Bar(progress, epochs, description)
    try:
        for epoch in range(1, epochs + 1):
            model.train()
            order = torch.randperm(episodes, generator=gen)
            total, count = 0.0, 0
            for index in torch.split(order, batch_size):
                loss = step(index)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), 5.0)
                opt.step()
                total += float(loss.detach()) * index.numel()
                count += index.numel()
            sched.step()
            model.eval()
            val = validate()
            losses.append(total / max(count, 1))
            vals.append(val)
            if val < best:
                best, best_epoch, since = val, epoch, 0
                best_state = copy.deepcopy(model.state_dict())
            else:
                since += 1
            bar.update(epoch, f"loss={losses[-1]:.4g} val_ade={val:.4f} best={best:.4f}"
                              f"@{best_epoch}")
            if since >= patience:
                break
    finally:
        bar.stop()
    model.load_state_dict(best_state)
    model.eval()
    return TrainingHistory(train_loss=tuple(losses), val_ade=tuple(vals),
                           best_epoch=best_epoch, best_val_ade=best,
                           seconds=time.perf_counter() - start)


class _Bar:
    """A rich progress bar over epochs (or nothing)."""

    def __init__(self, enabled: bool, epochs: int, description: str) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.bar = Progress(TextColumn(f"[bold]{description}"), BarColumn(),
                            TextColumn("{task.completed}/{task.total} {task.fields[info]}"),
                            TimeElapsedColumn())
        self.bar.start()
        self.task = self.bar.add_task(description, total=epochs, info="")

    def update(self, epoch: int, info: str) -> None:
        if self.enabled:
            self.bar.update(self.task, completed=epoch, info=info)

    def stop(self) -> None:
        if self.enabled:
            self.bar.stop()
