"""Training the learned game cost through the equilibrium (issue 12, part 2).

The cost networks (:class:`madg.learn.game_cost.GameCostNet`) and one private embedding
per (training episode, agent) are trained by the equilibrium likelihood of the
demonstrations (:func:`madg.learn.game_likelihood.game_log_likelihood`), batched over
episode windows, plus the paper's embedding loss (||e|| - 1)^2 (weight 0.1):

    loss = -mean_{games ok, t, i} log p_{t,i} / m + w_emb mean (||e|| - 1)^2
           [+ w_dyn dynamics loss, learned dynamics only].

Dynamics: the data's built-in model (``dynamics_by_name``) when it names one, with the
demonstrated controls, or for state-only data the controls that reproduce the states
(``invert_controls``); otherwise (``"unknown"`` dynamics) a :class:`LearnedDynamics`
network is the game's dynamics, trained by the one-step dynamics loss. Without recorded
controls the controls are latent: the closed-form controls of each observed step under
the current network (:meth:`LearnedDynamics.latent_controls`, detached: data to the
cost), after a warm-up fitting the dynamics alone (:func:`fit_dynamics`). So state-only
data trains with no hand-written configuration.

Windows: by default each window is a whole episode (the data's games are full-horizon
games, so the expansion's horizon is the agents'); ``window`` L < T cuts episodes into
windows of L steps whose game ends with the window (a shorter horizon than the agents').

Games whose LQ expansion is ill-posed even after the regularising shift are skipped for
that step (counted per epoch). A non-finite loss or gradient skips the step (counted);
an epoch whose parameters end non-finite, or whose batches were mostly non-finite, is
replayed once from the last good state with a smaller step (``recovery_lr_factor``),
and said so, before training stops with a NonFiniteError.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, NonFiniteError, ShapeError
from madg.game.dynamics import DYNAMICS, Dynamics, dynamics_by_name, invert_controls
from madg.game.game import Agent, Game
from madg.learn.game_cost import GameCost, GameCostNet, GameCostSpec
from madg.learn.game_dynamics import (
    LearnedDynamics,
    dynamics_loss,
    fit_dynamics,
    latent_dynamics_loss,
)
from madg.learn.game_likelihood import Jacobians, game_log_likelihood
from madg.learn.game_settings import GameTrainSettings
from madg.learn.losses import embedding_loss
from madg.learn.training_state import restore, snapshot

if TYPE_CHECKING:
    from madg.learn.game_encoder import EmbeddingEncoder


@dataclass(frozen=True)
class EpochMetrics:
    """One epoch: means over its steps."""

    epoch: int
    nll: float
    """-log p per agent, step and control entry (nats)."""
    embedding: float
    dynamics: float
    skipped_games: int
    """Windows whose LQ expansion stayed ill-posed (skipped in that step)."""
    nonfinite_steps: int
    lr: float
    seconds: float
    recovered: bool = False


@dataclass
class GameModel:
    """A trained learned game: the cost networks, the dynamics and the embeddings of
    the training agents.

    Attributes:
        cost: the shared cost networks.
        dynamics: the per-agent dynamics of the game (built-in model or learned).
        dynamics_name: the data's dynamics name ("unknown" for learned dynamics).
        dt: time step.
        embeddings: (E_train, N, d) embeddings of the training agents.
        settings: the training settings.
        history: per-epoch metrics.
        encoder: the amortised embedding encoder of new agents' prefixes
            (:func:`madg.learn.game_encoder.train_embedding_encoder`), or None.
    """

    cost: GameCostNet
    dynamics: Dynamics
    dynamics_name: str
    dt: float
    embeddings: Tensor
    settings: GameTrainSettings
    history: list[EpochMetrics] = field(default_factory=list)
    encoder: EmbeddingEncoder | None = None
    control_noise_std: float = 0.0
    """sigma of the likelihood's control observation noise, in the controls' units (the
    settings' ``control_noise`` times the training controls' std); every likelihood of
    this model (training, the encoder, new agents' fits) uses it."""

    @property
    def device(self) -> torch.device:
        """Where the cost networks live (the model's device)."""
        return next(self.cost.parameters()).device

    @property
    def learned_dynamics(self) -> bool:
        return isinstance(self.dynamics, LearnedDynamics)

    @property
    def control_dim(self) -> int:
        return int(self.dynamics.control_dim)

    def jacobians(self) -> Jacobians:
        return self.dynamics.jacobians  # type: ignore[attr-defined]

    def observed_controls(self, states: Tensor, controls: Tensor | None = None,
                          dynamics: str | None = None) -> Tensor | None:
        """The controls (..., T, N, m) of observed states (..., T+1, N, n) in this model:
        the recorded ``controls`` where given (of the model's size), else those inverted
        from the built-in model ``dynamics`` names, else (learned dynamics) the latent
        controls of the model's dynamics (detached); None where none of these exists."""
        m = self.control_dim
        if controls is None and dynamics is not None:
            controls = invert_controls(states, dynamics, self.dt)
        if controls is not None and (not self.learned_dynamics or controls.shape[-1] == m):
            return controls
        if not isinstance(self.dynamics, LearnedDynamics):
            return None
        with torch.no_grad():
            return self.dynamics.latent_controls(states[..., :-1, :, :].float(),
                                                 states[..., 1:, :, :].float())

    def mean_embedding(self) -> Tensor:
        """(d,) the mean training embedding (the start of a new agent's fit)."""
        return self.embeddings.reshape(-1, self.embeddings.shape[-1]).mean(0)

    def game(self, embeddings: Tensor, horizon: int, goals: Tensor | None = None,
             anchors: Tensor | None = None) -> Game:
        """The learned game of B episodes with embeddings (B, N, d) (and goals (B, N, 2)
        in the goal-conditioned mode, the agents' first states (B, N, n) in the anchored
        one), any N."""
        B, N, _ = embeddings.shape
        if self.cost.spec.anchored and anchors is None:
            raise ShapeError("the anchored learned game needs the agents' first states")
        agents = tuple(Agent(dynamics=self.dynamics, cost=GameCost(self.cost, i, N),
                             name=f"agent{i}") for i in range(N))
        params = []
        for i in range(N):
            p = {"embedding": embeddings[:, i].detach().to(torch.float64)}
            if goals is not None:
                p["goal"] = goals[:, i].detach().to(torch.float64)
            if anchors is not None and self.cost.spec.anchored:
                p["anchor"] = anchors[:, i].detach().to(torch.float64)
            params.append(p)
        return Game(agents=agents, horizon=horizon, dt=self.dt, params=tuple(params))


def resolve_dynamics(data: Dataset, settings: GameTrainSettings) -> str:
    """"known" or "learned" for this data."""
    if settings.dynamics == "known" and data.dynamics not in DYNAMICS:
        raise DataError(f"dynamics 'known' asked for, but the data's dynamics {data.dynamics!r} "
                        f"are not built in ({', '.join(sorted(DYNAMICS))})")
    if settings.dynamics == "auto":
        return "known" if data.dynamics in DYNAMICS else "learned"
    return settings.dynamics


def demonstrated_controls(data: Dataset) -> Tensor | None:
    """The recorded controls, else those inverted from a built-in model, else None."""
    if data.controls is not None:
        return data.controls
    return invert_controls(data.states, data.dynamics, data.dt)


def _windows(E: int, T: int, L: int | None) -> Tensor:
    """(W, 3) windows (episode, start, length)."""
    if L is None or L >= T:
        return torch.stack([torch.arange(E), torch.zeros(E, dtype=torch.long),
                            torch.full((E,), T)], dim=1)
    starts = list(range(0, T - L + 1, L))
    rows = [(e, s, L) for e in range(E) for s in starts]
    return torch.tensor(rows, dtype=torch.long)


def _cosine(epoch: int, epochs: int) -> float:
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * epoch / max(epochs, 1)))


def train_game_cost(
    data: Dataset,
    settings: GameTrainSettings | None = None,
    split: str = "train",
    log: Callable[[str], None] | None = None,
    on_epoch: Callable[[EpochMetrics], None] | None = None,
    device: str | torch.device = "cpu",
) -> GameModel:
    """Train the learned game cost on the ``split`` episodes of ``data``; same seed,
    same numbers. ``log`` gets one line per epoch (and one per recovery);
    ``on_epoch`` each finished epoch's metrics (a command writes them as they come).
    ``device``: where the networks, embeddings and data live (the random draws are made
    on the CPU, so a seed gives the same initialisation on every device)."""
    *_, model = game_training(data, settings, split, log, on_epoch, device)
    return model


def game_training(
    data: Dataset,
    settings: GameTrainSettings | None = None,
    split: str = "train",
    log: Callable[[str], None] | None = None,
    on_epoch: Callable[[EpochMetrics], None] | None = None,
    device: str | torch.device = "cpu",
) -> Iterator[GameModel]:
    """:func:`train_game_cost` one epoch at a time: yields the model after each epoch
    (once, untrained, for ``epochs=0``), its embeddings a copy of that epoch's. Paused
    and resumed, a training gives the numbers of one run through (the random draws come
    from generators of its own), so trainings may be advanced in turns."""
    s = settings or GameTrainSettings()
    dev = torch.device(device)
    train = data.split_subset(split) if split != "all" else data
    if train.num_episodes == 0:
        raise DataError(f"the {split} split is empty: nothing to train the game cost on")
    E, T, N, n = train.num_episodes, train.horizon, train.num_agents, train.state_dim
    states = train.states.float().to(dev)
    goals = None
    if s.goal_conditioned:
        if "goal" not in train.params:
            raise DataError("goal_conditioned training needs the data's goals (params['goal'])")
        goals = train.params["goal"].float().to(dev)
    mode = resolve_dynamics(train, s)
    controls = demonstrated_controls(train) if mode == "known" else train.controls
    if controls is not None:
        controls = controls.float().to(dev)
    gen = torch.Generator().manual_seed(s.seed)
    with torch.random.fork_rng():
        torch.manual_seed(s.seed)
        if mode == "known":
            assert controls is not None
            dyn: Dynamics = dynamics_by_name(train.dynamics, train.dt)
            m = int(controls.shape[-1])
            latent = False
        else:
            m = int(controls.shape[-1]) if controls is not None else (
                s.control_dim or 2)
            # Latent controls: control-affine by construction (their scale is otherwise
            # free and the likelihood shrinks them); recorded controls keep the
            # unconstrained network (their scale is the data's).
            latent = controls is None
            ld = LearnedDynamics(n, m, train.dt, s.dynamics_hidden,
                                 latent and s.dynamics_affine,
                                 "innovation" if s.latent_gauge == "innovation"
                                 else "orthonormal").float()
            ld = ld.to(dev)
            ld.fit_normalisation(states)
            dyn = ld
        spec = GameCostSpec(state_dim=n, control_dim=m, embedding_dim=s.embedding_dim,
                            hidden=s.hidden, layers=s.layers, activation=s.activation,
                            goal_conditioned=s.goal_conditioned, terminal=s.terminal,
                            anchored=s.anchored is True)
        net = GameCostNet(spec).float().to(dev)  # float32 whatever the default dtype
    net.fit_normalisation(states, controls if controls is not None
                          else torch.ones(2, m, device=dev), goals)
    if controls is None and isinstance(dyn, LearnedDynamics) and dyn.control_affine:
        with torch.no_grad():  # latent controls are in unit scale by construction
            net.control_std.fill_(1.0)
    emb = torch.randn(E, N, s.embedding_dim, generator=gen, dtype=torch.float32)
    emb = nn.Parameter((emb / emb.norm(dim=-1, keepdim=True)).to(dev))
    if latent:
        assert isinstance(dyn, LearnedDynamics)
        fit_dynamics(dyn, states, s.dynamics_warmup, s.lr, seed=s.seed, log=log)

    groups: list[dict[str, Any]] = [{"params": list(net.parameters()), "lr": s.lr},
              {"params": [emb], "lr": s.embedding_lr}]
    if isinstance(dyn, LearnedDynamics):
        groups.append({"params": list(dyn.parameters()), "lr": s.lr})
    opt = torch.optim.Adam(groups)
    base_lrs = [g["lr"] for g in groups]
    params = [p for g in groups for p in g["params"]]

    windows = _windows(E, T, s.window).to(dev)
    W = windows.shape[0]
    model = GameModel(cost=net, dynamics=dyn, dynamics_name=train.dynamics if mode == "known"
                      else "unknown", dt=float(train.dt), embeddings=emb.data, settings=s)

    sigma = 0.0
    if s.control_noise > 0:
        scale = (controls if controls is not None else dyn.latent_controls(  # type: ignore
            states[:, :-1], states[:, 1:]).detach())
        sigma = s.control_noise * float(scale.std())
    model.control_noise_std = sigma
    jac: Jacobians = dyn.jacobians  # type: ignore[attr-defined]
    if isinstance(dyn, LearnedDynamics) and not s.likelihood_trains_dynamics:
        jac = functools.partial(dyn.jacobians, create_graph=False)

    def batch_loss(idx: Tensor) -> tuple[Tensor, dict[str, float], int]:
        ep, st, L = windows[idx, 0], windows[idx, 1], int(windows[idx[0], 2])
        steps = st.unsqueeze(1) + torch.arange(L + 1, device=dev)
        x = states[ep.unsqueeze(1), steps]  # (b, L+1, N, n)
        dyn_l = torch.zeros((), dtype=torch.float32, device=dev)
        if latent:  # the latent controls of the current dynamics (data to the cost)
            assert isinstance(dyn, LearnedDynamics)
            dyn_l, u = latent_dynamics_loss(dyn, x[:, :-1], x[:, 1:])
        else:
            assert controls is not None
            u = controls[ep.unsqueeze(1), steps[:, :-1]]
        e = emb[ep]
        g = None if goals is None else goals[ep]
        anchors = states[ep, 0] if spec.anchored else None  # the episode's start, any window
        lik = game_log_likelihood(net, jac, x, u, e, g, s.temperature, sigma, anchors)
        ok = lik.ok
        count = int(ok.sum()) * L * N * m
        nll = -lik.log_prob.sum() / max(count, 1)
        emb_l, _ = embedding_loss(e)
        loss = nll + s.embedding_weight * emb_l
        if isinstance(dyn, LearnedDynamics):
            if not latent:
                dyn_l = dynamics_loss(dyn, x, u)
            loss = loss + s.dynamics_weight * dyn_l
        return loss, {"nll": float(nll.detach()), "embedding": float(emb_l.detach()),
                      "dynamics": float(dyn_l.detach())}, int((~ok).sum())

    if s.epochs == 0:
        model.embeddings = emb.detach().clone()
        yield model
    good_state = snapshot(net, dyn, emb, opt)
    recoveries = 0
    lr_scale = 1.0
    epoch = 0
    while epoch < s.epochs:
        start = time.perf_counter()
        for g_, base in zip(opt.param_groups, base_lrs, strict=True):
            g_["lr"] = base * _cosine(epoch, s.epochs) * lr_scale
        order = torch.randperm(W, generator=torch.Generator().manual_seed(
            s.seed * 1000 + epoch)).to(dev)
        sums = {"nll": 0.0, "embedding": 0.0, "dynamics": 0.0}
        steps_done = skipped = nonfinite = 0
        for chunk in torch.split(order, s.batch_size):
            loss, parts, bad = batch_loss(chunk)
            skipped += bad
            if not torch.isfinite(loss):
                nonfinite += 1
                continue
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(params, s.clip)
            if not torch.isfinite(gn):
                nonfinite += 1
                continue
            opt.step()
            steps_done += 1
            for k in sums:
                sums[k] += parts[k]
        finite = all(bool(torch.isfinite(p).all()) for p in params)
        # more non-finite steps than finite ones (an epoch with no finite step among them)
        if not finite or nonfinite > steps_done:
            if recoveries >= s.max_recoveries:
                big = float(data.states.abs().max())
                raise NonFiniteError(
                    f"game-cost training: non-finite loss or parameters in epoch {epoch} "
                    f"({nonfinite} of {nonfinite + steps_done} steps) after {recoveries} "
                    "recovery from the last good state" + (
                        f"; the data's states reach {big:.3g} in magnitude at dt "
                        f"{data.dt:g} s: check their units" if big > 1e3 else ""))
            recoveries += 1
            lr_scale *= s.recovery_lr_factor
            restore(good_state, net, dyn, emb, opt)
            if log:
                log(f"epoch {epoch}: non-finite state ({nonfinite} steps); recovered from the "
                    f"last good state, step x{lr_scale:g}")
            continue
        good_state = snapshot(net, dyn, emb, opt)
        done = max(steps_done, 1)
        m_ = EpochMetrics(epoch=epoch, nll=sums["nll"] / done,
                          embedding=sums["embedding"] / done, dynamics=sums["dynamics"] / done,
                          skipped_games=skipped,
                          nonfinite_steps=nonfinite, lr=opt.param_groups[0]["lr"],
                          seconds=time.perf_counter() - start, recovered=recoveries > 0)
        model.history.append(m_)
        if on_epoch is not None:
            on_epoch(m_)
        if log:
            log(f"epoch {epoch + 1}/{s.epochs}: nll {m_.nll:.4f} emb {m_.embedding:.4f} "
                f"dyn {m_.dynamics:.4f} skipped {skipped} nonfinite {nonfinite} "
                f"{m_.seconds:.1f} s")
        epoch += 1
        model.embeddings = emb.detach().clone()
        yield model


def settings_dict(s: GameTrainSettings) -> dict[str, object]:
    """The settings as a JSON-serialisable dict (to write next to outputs)."""
    return asdict(s)
