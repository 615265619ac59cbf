"""Behaviour-cloning baseline: an MLP from the recent state history to each agent's
control, rolled out through the known dynamics.

Input for agent i at step t (ego-centric, one network shared by all agents): its own
state x_t^i, then the last h states of every agent (ego first, the others in cyclic
order i+1, i+2, ...) with positions taken relative to p_t^i, and a one-hot agent index
(agents of a scenario may play different roles). Output: u_t^i. The regression targets
are the data's controls, or, where the data has none, the controls that reproduce the
recorded next states (:func:`inverse_controls`). Histories before step 0 repeat the
first state. Inputs and controls are standardised with the training statistics; the
loss is the mean squared error of the standardised controls.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, InvalidValueError, ShapeError
from madg.evaluate.protocol import PredictionInfo
from madg.game.dynamics import DYNAMICS, Dynamics, dynamics_by_name, invert_controls


def dynamics_model(name: str, dt: float) -> Dynamics:
    """The per-agent dynamics model called ``name`` (DataError for unknown dynamics)."""
    if name not in DYNAMICS:
        raise DataError(
            f"dynamics {name!r} are not known; behaviour cloning rolls out through known "
            f"dynamics ({', '.join(sorted(DYNAMICS))})"
        )
    return dynamics_by_name(name, dt)


def inverse_controls(states: Tensor, dynamics: str, dt: float) -> Tensor:
    """Controls (E, T, N, 2) that take states (E, T+1, N, 4) from each step to the next.

    The model's own exact inversion (madg.game.dynamics.invert_controls).
    """
    dynamics_model(dynamics, dt)
    if states.ndim != 4 or states.shape[-1] != 4:
        raise ShapeError(f"states must be (E, T+1, N, 4), got {tuple(states.shape)}")
    controls = invert_controls(states, dynamics, dt)
    assert controls is not None
    return controls


def history_windows(states: Tensor, history: int) -> Tensor:
    """Windows (E, L, h, N, n) of the h states ending at each step 0..L-1 of states
    (E, L, N, n), most recent first; steps before 0 repeat state 0."""
    first = states[:, :1].expand(-1, history - 1, -1, -1)
    padded = torch.cat([first, states], dim=1)  # (E, L + h - 1, N, n)
    L = states.shape[1]
    lags = [padded[:, history - 1 - lag : history - 1 - lag + L] for lag in range(history)]
    return torch.stack(lags, dim=2)


def ego_features(window: Tensor, position: tuple[int, int] = (0, 1)) -> Tensor:
    """Ego-centric inputs (..., N, F) from state windows (..., h, N, n), most recent
    first; F = n + h N n + N."""
    *lead, h, N, n = window.shape
    pos = list(position)
    rows = []
    for i in range(N):
        order = [(i + j) % N for j in range(N)]
        w = window[..., order, :].clone()  # (..., h, N, n), ego first
        w[..., pos] = w[..., pos] - window[..., 0:1, i : i + 1, pos]
        onehot = window.new_zeros(*lead, N)
        onehot[..., i] = 1.0
        rows.append(torch.cat([window[..., 0, i, :], w.flatten(-3), onehot], dim=-1))
    return torch.stack(rows, dim=-2)


class ControlMLP(nn.Module):
    """Standardised MLP: ego features (..., F) to one control (..., m)."""

    x_mean: Tensor
    x_std: Tensor
    u_mean: Tensor
    u_std: Tensor

    def __init__(self, stats: dict[str, Tensor], hidden: tuple[int, ...]) -> None:
        super().__init__()
        for k, v in stats.items():
            self.register_buffer(k, v)
        layers: list[nn.Module] = []
        d = int(stats["x_mean"].numel())
        for width in hidden:
            layers += [nn.Linear(d, width), nn.SiLU()]
            d = width
        layers.append(nn.Linear(d, int(stats["u_mean"].numel())))
        self.net = nn.Sequential(*layers)

    def normalized(self, features: Tensor) -> Tensor:
        """Standardised controls of standardised-on-the-fly features (..., F)."""
        return self.net((features - self.x_mean) / self.x_std)

    def forward(self, features: Tensor) -> Tensor:
        return self.normalized(features) * self.u_std + self.u_mean


@dataclass(frozen=True)
class BCSettings:
    """Settings of :func:`train_behaviour_cloning`."""

    history: int = 4
    """h: states of every agent the policy sees (the current one and h-1 before it)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the MLP."""
    steps: int = 1500
    """Adam steps."""
    batch_size: int = 512
    """Samples (agent, step) per Adam step."""
    lr: float = 3e-3
    """Adam learning rate (cosine-decayed to 5 % of it)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    seed: int = 0
    """Seed of the initialisation and the mini-batches."""

    def __post_init__(self) -> None:
        if self.history < 1 or self.steps < 0 or self.batch_size < 1:
            raise InvalidValueError("history and batch_size must be >= 1 and steps >= 0")


@dataclass(frozen=True)
class BehaviourCloning:
    """A trained behaviour-cloning policy; calling it is the protocol's predictor.

    Attributes:
        network: the control MLP (float32).
        dynamics: the dynamics name the rollouts step through.
        dt: time step (s).
        history: h.
        num_agents: N the policy was trained for.
        losses: (steps,) training loss per Adam step.
    """

    network: ControlMLP
    dynamics: str
    dt: float
    history: int
    num_agents: int
    losses: Tensor

    @torch.no_grad()
    def controls(self, window: Tensor) -> Tensor:
        """Controls (E, N, m) from windows (E, h, N, n) of the last h states, most recent
        first."""
        if window.shape[-2] != self.num_agents:
            raise ShapeError(f"the policy was trained for {self.num_agents} agents, got "
                             f"{window.shape[-2]}")
        p = next(self.network.parameters())
        return self.network(ego_features(window.to(p))).to(window.dtype)

    @torch.no_grad()
    def rollout(self, observed: Tensor, steps: int) -> Tensor:
        """States (E, steps, N, n) after observed states (E, k+1, N, n)."""
        f = dynamics_model(self.dynamics, self.dt)
        traj = list(history_windows(observed, self.history)[:, -1].unbind(1))  # recent first
        out = []
        for _ in range(steps):
            window = torch.stack(traj[: self.history], dim=1)
            u = self.controls(window)
            x = f(window[:, 0], u)
            traj.insert(0, x)
            out.append(x)
        return torch.stack(out, dim=1)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        return self.rollout(observed, info.steps)


def training_pairs(data: Dataset, history: int) -> tuple[Tensor, Tensor]:
    """Ego features (S, F) and controls (S, m) of every agent and step of ``data``."""
    controls = data.controls
    if controls is None:
        controls = inverse_controls(data.states, data.dynamics, data.dt)
    windows = history_windows(data.states[:, :-1], history)  # (E, T, h, N, n)
    x = ego_features(windows)  # (E, T, N, F)
    return x.reshape(-1, x.shape[-1]), controls.reshape(-1, controls.shape[-1])


def train_behaviour_cloning(
    data: Dataset, settings: BCSettings | None = None, split: str = "train"
) -> BehaviourCloning:
    """Fit the behaviour-cloning MLP on the ``split`` episodes of ``data``; deterministic
    for a given ``settings.seed``."""
    settings = settings or BCSettings()
    dynamics_model(data.dynamics, data.dt)  # fail early: rollouts need known dynamics
    train = data.split_subset(split) if split != "all" else data
    if train.num_episodes == 0:
        raise DataError(f"the {split} split is empty: nothing to train behaviour cloning on")
    x, u = training_pairs(train, settings.history)
    x, u = x.float(), u.float()
    stats = {
        "x_mean": x.mean(0),
        "x_std": x.std(0).clamp(min=1e-6),
        "u_mean": u.mean(0),
        "u_std": u.std(0).clamp(min=1e-6),
    }
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        net = ControlMLP(stats, settings.hidden)
    gen = torch.Generator().manual_seed(settings.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=max(settings.steps, 1), eta_min=0.05 * settings.lr
    )
    target = (u - stats["u_mean"]) / stats["u_std"]
    losses = []
    for _ in range(settings.steps):
        idx = torch.randint(0, x.shape[0], (min(settings.batch_size, x.shape[0]),),
                            generator=gen)
        loss = ((net.normalized(x[idx]) - target[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.detach())
    net.eval()
    return BehaviourCloning(
        network=net,
        dynamics=data.dynamics,
        dt=float(data.dt),
        history=settings.history,
        num_agents=data.num_agents,
        losses=torch.stack(losses) if losses else torch.zeros(0),
    )
