"""Amortised inference of a new agent's private embedding from an observed prefix
(issue 12: guided cost learning's amortised inference).

After the learned game is trained (:func:`madg.learn.game_train.train_game_cost`), a small
encoder regresses each training agent's learned embedding from the states of steps
0..k of its episode, over random k in [``min_observed``, ``max_observed``], so one
encoder serves every k. The game's networks are frozen (only the encoder learns).

Agent i's input is expressed in its own frame: origin at its first observed position
p_i(0), first axis along its displacement over the prefix p_i(k) - p_i(0) (the heading;
the x axis when it has not moved):

    ego_t    = (R (p_i(t) - p_i(0)) / L, R v_i(t) / V, t / max_observed)
    pair_tj  = (R (p_j(t) - p_i(t)) / L, R (v_j(t) - v_i(t)) / V, (1 + |.|^2)^-1/2)
    static   = ((x_i(0) - mu) / sigma, (x_i(k) - mu) / sigma, k / max_observed)

with v the finite-difference velocity of the positions, L and V the training data's
position and velocity scales. The pairs are embedded by one MLP and summed over the
other agents (permutation invariant, any N; zero for a lone agent), a GRU runs over the
steps of [ego_t, sum_j phi(pair_tj)], and an MLP maps its last state and ``static`` to
the embedding. The absolute states enter ``static`` because the learned cost sees them.

After the regression, ``likelihood_epochs`` of fine-tuning train the encoder through the
game: the learned game's equilibrium likelihood of each training episode's whole
demonstration with e = encoder(prefix), random k, plus a small regression term (the
regression target is not aligned with prediction error: embedding directions differ in
how much they move the equilibrium). The best held-out NLL's state is kept.

``residual_std`` (per k, per entry) is the encoder's error on training episodes held
out from its fit: the scale of the Gaussian prior N(encoder(prefix), diag(std^2)) of the
predictor's likelihood fit (:class:`madg.learn.game_predictor.GamePredictor`).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from madg.data.dataset import Dataset
from madg.errors import DataError, InvalidValueError

if TYPE_CHECKING:
    from madg.learn.game_train import GameModel

PAIR_FEATURES = 5
EGO_FEATURES = 5
MIN_ENCODER_EPISODES = 4
"""Training episodes the embedding encoder needs (it holds some out to measure itself)."""


@dataclass(frozen=True)
class EncoderSettings:
    """Settings of :func:`train_embedding_encoder`."""

    hidden: int = 64
    """Width of the pair MLP, the GRU and the head."""
    min_observed: int = 5
    """Smallest k (steps 0..k observed) drawn in training."""
    max_observed: int = 30
    """Largest k drawn in training (a longer prefix is cut to its first max_observed + 1
    steps: the embedding is constant over the episode, and those are what it was trained
    on)."""
    epochs: int = 400
    """Passes over the encoder's training episodes (early-stopped)."""
    patience: int = 40
    """Epochs without a better held-out error before stopping."""
    batch_size: int = 64
    """Episodes per Adam step (all agents of each)."""
    lr: float = 3e-3
    """Adam learning rate."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    holdout: float = 0.15
    """Fraction of the training episodes held out for early stopping and the residual
    scale (their embeddings are targets the encoder never fits)."""
    seed: int = 0
    """Seed of the initialisation, the held-out choice and the k draws."""
    likelihood_epochs: int = 20
    """Epochs of fine-tuning by the learned game's equilibrium likelihood after the
    regression (0: regression only). Crossing val split, model seed 0: ADE at k = 5 / 10 /
    20 0.397 / 0.314 / 0.203 by regression, 0.377 / 0.299 / 0.197 after 20 epochs."""
    likelihood_weight: float = 0.1
    """Weight of the regression term (the regulariser) in the fine-tuning loss."""
    likelihood_lr: float = 1e-3
    """Adam learning rate of the fine-tuning."""
    likelihood_batch: int = 32
    """Episodes per fine-tuning step (one LQ pass each)."""

    def __post_init__(self) -> None:
        if not 1 <= self.min_observed <= self.max_observed:
            raise InvalidValueError("need 1 <= min_observed <= max_observed")
        if not 0.0 < self.holdout < 1.0:
            raise InvalidValueError("holdout must be in (0, 1)")
        if self.epochs < 1 or self.batch_size < 1 or self.patience < 1:
            raise InvalidValueError("epochs, batch_size and patience must be >= 1")
        if self.likelihood_epochs < 0 or self.likelihood_batch < 1:
            raise InvalidValueError("likelihood_epochs must be >= 0 and likelihood_batch >= 1")
        if self.likelihood_weight < 0 or not self.likelihood_lr > 0:
            raise InvalidValueError("likelihood_weight must be >= 0 and likelihood_lr > 0")


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.SiLU()]
    return nn.Sequential(*layers[:-1])


class EmbeddingEncoder(nn.Module):
    """Embeddings (E, N, d) of the agents of observed states (E, k+1, N, n)."""

    state_mean: Tensor
    state_std: Tensor
    scales: Tensor
    residual_std: Tensor

    def __init__(self, state_dim: int, embedding_dim: int, dt: float, hidden: int = 64,
                 min_observed: int = 5, max_observed: int = 30,
                 position: tuple[int, int] = (0, 1)) -> None:
        super().__init__()
        self.state_dim, self.embedding_dim, self.dt = state_dim, embedding_dim, dt
        self.hidden, self.min_observed, self.max_observed = hidden, min_observed, max_observed
        self.position = (int(position[0]), int(position[1]))
        self.pair = _mlp([PAIR_FEATURES, hidden, hidden])
        self.gru = nn.GRU(EGO_FEATURES + hidden, hidden, batch_first=True)
        self.head = _mlp([hidden + 2 * state_dim + 1, hidden, embedding_dim])
        self.register_buffer("state_mean", torch.zeros(state_dim))
        self.register_buffer("state_std", torch.ones(state_dim))
        self.register_buffer("scales", torch.ones(2))  # L (positions), V (velocities)
        self.register_buffer("residual_std", torch.ones(max_observed - min_observed + 1,
                                                        embedding_dim))

    def config(self) -> dict[str, Any]:
        """The constructor's arguments (to rebuild it from a checkpoint)."""
        return {"state_dim": self.state_dim, "embedding_dim": self.embedding_dim,
                "dt": self.dt, "hidden": self.hidden, "min_observed": self.min_observed,
                "max_observed": self.max_observed, "position": list(self.position)}

    @torch.no_grad()
    def fit_normalisation(self, states: Tensor) -> None:
        """Scales from training states (E, T+1, N, n)."""
        s = states.reshape(-1, self.state_dim).to(self.state_mean)
        self.state_mean.copy_(s.mean(0))
        self.state_std.copy_(s.std(0).clamp(min=1e-3))
        p = states[..., list(self.position)].to(self.state_mean)
        v = (p[:, 1:] - p[:, :-1]) / self.dt
        self.scales.copy_(torch.stack([p.std().clamp(min=1e-3), v.std().clamp(min=1e-3)]))

    def prior_std(self, k: int) -> Tensor:
        """(d,) the held-out residual scale at k observed steps (clamped to the trained
        range)."""
        j = min(max(k, self.min_observed), self.max_observed) - self.min_observed
        return self.residual_std[j]

    def features(self, observed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(E N, K, 5) ego steps, (E N, K, N-1, 5) pair steps and (E N, 2n+1) static
        inputs of observed states (E, k+1, N, n); K = min(k, max_observed) + 1 (the
        first steps)."""
        E, k1, N, n = observed.shape
        if n != self.state_dim:
            raise DataError(f"the encoder was trained on states of {self.state_dim} entries, "
                            f"the data has {n}")
        x = observed.to(self.state_mean)[:, : self.max_observed + 1]
        K = x.shape[1]
        L, V = self.scales[0], self.scales[1]
        p = x[..., list(self.position)]  # (E, K, N, 2)
        v = torch.cat([torch.zeros_like(p[:, :1]), (p[:, 1:] - p[:, :-1]) / self.dt], dim=1)
        if K > 1:
            v[:, 0] = v[:, 1]
        h = p[:, -1] - p[:, 0]  # (E, N, 2) heading
        norm = h.norm(dim=-1, keepdim=True)
        moved = norm > 1e-6 * L
        h = torch.where(moved, h / norm.clamp(min=1e-12), h.new_tensor([1.0, 0.0]))
        R = torch.stack([h, torch.stack([-h[..., 1], h[..., 0]], -1)], dim=-2)  # (E, N, 2, 2)

        def rot(a: Tensor) -> Tensor:  # a (E, K, N, ..., 2) -> agent i's frame
            extra = a.ndim - 4
            Ri = R.reshape(E, 1, N, *([1] * extra), 2, 2)
            return (Ri @ a.unsqueeze(-1)).squeeze(-1)

        t = torch.arange(K).to(x) / self.max_observed
        ego = torch.cat([rot(p - p[:, :1]) / L, rot(v) / V,
                         t.reshape(1, K, 1, 1).expand(E, K, N, 1)], dim=-1)
        others = torch.tensor([[j for j in range(N) if j != i] for i in range(N)],
                              dtype=torch.long, device=x.device).reshape(N, N - 1)
        dp = p[:, :, others] - p.unsqueeze(3)  # (E, K, N, N-1, 2)
        dv = v[:, :, others] - v.unsqueeze(3)
        dpr, dvr = rot(dp) / L, rot(dv) / V
        prox = (1 + (dpr ** 2).sum(-1, keepdim=True)).rsqrt()
        pair = torch.cat([dpr, dvr, prox], dim=-1)
        z = (x - self.state_mean) / self.state_std
        kk = torch.full((E, N, 1), (K - 1) / self.max_observed).to(x)
        static = torch.cat([z[:, 0], z[:, -1], kk], dim=-1)
        return (ego.transpose(1, 2).reshape(E * N, K, EGO_FEATURES),
                pair.transpose(1, 2).reshape(E * N, K, N - 1, PAIR_FEATURES),
                static.reshape(E * N, -1))

    def forward(self, observed: Tensor) -> Tensor:
        E, _, N, _ = observed.shape
        return self.embed(*self.features(observed), N).to(observed.dtype)

    def embed(self, ego: Tensor, pair: Tensor, static: Tensor, agents: int) -> Tensor:
        """Embeddings (E, N, d) of the :meth:`features` of E episodes of N = ``agents``."""
        pooled = self.pair(pair).sum(2)  # (E N, K, H); zeros for a lone agent
        _, hN = self.gru(torch.cat([ego, pooled], dim=-1))
        out = self.head(torch.cat([hN[-1], static], dim=-1))
        return out.reshape(-1, agents, self.embedding_dim)


class PrefixEmbeddings:
    """The encoder's embeddings of training episodes' prefixes, their :meth:`features`
    computed once per k for every episode (they hold no parameter) where they take at
    most ``budget`` bytes, else for each call's episodes."""

    def __init__(self, enc: EmbeddingEncoder, states: Tensor, budget: int = 1 << 28) -> None:
        self.enc, self.states = enc, states
        E, _, N, n = states.shape
        steps = sum(k + 1 for k in range(enc.min_observed, enc.max_observed + 1))
        size = E * N * (steps * (EGO_FEATURES + (N - 1) * PAIR_FEATURES)
                        + (enc.max_observed - enc.min_observed + 1) * (2 * n + 1))
        self.cached = size * states.element_size() <= budget
        self._features: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
        self._agents = torch.arange(N, device=states.device)

    def __call__(self, episodes: Tensor, k: int) -> Tensor:
        """(len(episodes), N, d): the embeddings of the episodes' steps 0..k."""
        if not self.cached:
            return self.enc(self.states[episodes, : k + 1])
        if k not in self._features:
            with torch.no_grad():
                self._features[k] = self.enc.features(self.states[:, : k + 1])
        N = self._agents.numel()
        rows = (episodes.unsqueeze(1) * N + self._agents).reshape(-1)
        ego, pair, static = (f[rows] for f in self._features[k])
        return self.enc.embed(ego, pair, static, N).to(self.states.dtype)


@dataclass(frozen=True)
class EncoderMetrics:
    """The encoder's held-out errors (mean squared error per embedding entry)."""

    epochs: int
    """Epochs run (early stopping included)."""
    best_epoch: int
    holdout_mse: float
    """Encoder, averaged over k in the trained range."""
    mean_embedding_mse: float
    """The mean training embedding as the guess (the negative control)."""
    mse_by_k: dict[int, float] = field(default_factory=dict)
    seconds: float = 0.0
    regression_nll: float | None = None
    """Held-out -log p per agent, step and control entry of the whole demonstrations
    with the regression's embeddings (averaged over k); None: no fine-tuning."""
    holdout_nll: float | None = None
    """The same after the likelihood fine-tuning (its best epoch, kept)."""
    likelihood_epochs: int = 0


@dataclass
class _Pending:
    """What the likelihood fine-tuning of a regression-only encoder needs to run later
    exactly as it would have run at once (:func:`finish_embedding_encoder`)."""

    train: Dataset
    states: Tensor
    target: Tensor
    fit: Tensor
    hold: Tensor
    ks_eval: list[int]
    generator_state: Tensor
    settings: EncoderSettings
    regression_epochs: int
    best_epoch: int
    seconds: float


@dataclass
class EncoderResult:
    """The trained encoder and its held-out metrics."""

    encoder: EmbeddingEncoder
    metrics: EncoderMetrics
    pending: _Pending | None = None
    """Set where the likelihood fine-tuning was deferred (``finetune=False``): the
    encoder is the regression's, with its own residual scale, until
    :func:`finish_embedding_encoder` runs the fine-tuning."""


def _prefix_mse(prefixes: PrefixEmbeddings, episodes: Tensor, target: Tensor, k: int) -> Tensor:
    """(d,) mean squared error per entry at k over ``episodes`` (their targets)."""
    with torch.no_grad():
        pred = prefixes(episodes, k)
    return ((pred - target) ** 2).reshape(-1, target.shape[-1]).mean(0)


def train_embedding_encoder(model: GameModel, data: Dataset,
                            settings: EncoderSettings | None = None,
                            log: Callable[[str], None] | None = None,
                            device: str | torch.device | None = None,
                            finetune: bool = True) -> EncoderResult:
    """Train an :class:`EmbeddingEncoder` on the training split of ``data`` (the episodes
    ``model`` was trained on, in order) to regress ``model.embeddings``; same seed, same
    numbers. The game's networks are not touched. ``device``: where the encoder trains
    (None: the model's; the random draws are made on the CPU). ``finetune=False`` stops
    after the regression (its residual scale and metrics set, ``pending`` kept):
    :func:`finish_embedding_encoder` then runs the likelihood fine-tuning, and the
    encoder it gives is the one a single call gives, bit for bit."""
    s = settings or EncoderSettings()
    dev = model.device if device is None else torch.device(device)
    train = data.split_subset("train")
    target = model.embeddings.detach().float().to(dev)
    if train.num_episodes != target.shape[0] or train.num_agents != target.shape[1]:
        raise DataError(f"the model has embeddings of {target.shape[0]} episodes x "
                        f"{target.shape[1]} agents, the data's training split "
                        f"{train.num_episodes} x {train.num_agents}: not the data it was "
                        f"trained on")
    E = train.num_episodes
    if E < MIN_ENCODER_EPISODES:
        raise DataError(f"the encoder needs at least {MIN_ENCODER_EPISODES} training "
                        f"episodes, got {E}")
    kmax = min(s.max_observed, train.horizon - 1)
    kmin = min(s.min_observed, kmax)
    states = train.states.float().to(dev)
    start = time.perf_counter()
    gen = torch.Generator().manual_seed(s.seed)
    with torch.random.fork_rng():
        torch.manual_seed(s.seed)
        enc = EmbeddingEncoder(train.state_dim, target.shape[-1], float(train.dt), s.hidden,
                               kmin, kmax,
                               getattr(model.dynamics, "position_indices", (0, 1))).float()
    enc = enc.to(dev)
    enc.fit_normalisation(states)
    perm = torch.randperm(E, generator=gen).to(dev)
    n_hold = max(1, int(round(s.holdout * E)))
    hold, fit = perm[:n_hold], perm[n_hold:]
    ks_eval = sorted({kmin, (kmin + kmax) // 2, kmax, min(max(10, kmin), kmax)})
    opt = torch.optim.Adam(enc.parameters(), lr=s.lr, weight_decay=s.weight_decay)

    prefixes = PrefixEmbeddings(enc, states)

    def holdout_mse() -> float:
        return float(torch.stack([_prefix_mse(prefixes, hold, target[hold], k).mean()
                                  for k in ks_eval]).mean())

    best, best_epoch, best_state = math.inf, -1, copy.deepcopy(enc.state_dict())
    epoch = 0
    for epoch in range(s.epochs):
        order = fit[torch.randperm(fit.numel(), generator=gen).to(dev)]
        for chunk in torch.split(order, s.batch_size):
            k = int(torch.randint(kmin, kmax + 1, (1,), generator=gen))
            pred = prefixes(chunk, k)
            loss = ((pred - target[chunk]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        err = holdout_mse()
        if err < best:
            best, best_epoch, best_state = err, epoch, copy.deepcopy(enc.state_dict())
        if log and epoch % 20 == 0:
            log(f"encoder epoch {epoch}: held-out mse {err:.4f} (best {best:.4f})")
        if epoch - best_epoch >= s.patience:
            break
    enc.load_state_dict(best_state)
    enc.eval()
    pending = _Pending(train, states, target, fit, hold, ks_eval, gen.get_state(), s, epoch + 1,
                       best_epoch, time.perf_counter() - start)
    if finetune or s.likelihood_epochs == 0:
        return _finish(enc, model, log, pending)
    result = EncoderResult(enc, _metrics(enc, pending, None), pending)
    if log:
        log(f"encoder: held-out mse {result.metrics.holdout_mse:.4f} by regression "
            f"(epoch {best_epoch + 1} of {epoch + 1}, {pending.seconds:.0f} s); "
            f"likelihood fine-tuning deferred")
    return result


def _metrics(enc: EmbeddingEncoder, p: _Pending,
             tuned: tuple[float, float, int] | None, seconds: float = 0.0) -> EncoderMetrics:
    """Set ``enc``'s residual scale from the held-out episodes and return its metrics."""
    target, hold = p.target, p.hold
    prefixes = PrefixEmbeddings(enc, p.states[hold])  # the held-out episodes' only
    held = torch.arange(hold.numel(), device=hold.device)
    with torch.no_grad():
        for j, k in enumerate(range(enc.min_observed, enc.max_observed + 1)):
            enc.residual_std[j] = _prefix_mse(prefixes, held, target[hold], k).sqrt()
    mean_guess = target[p.fit].reshape(-1, target.shape[-1]).mean(0)
    mean_mse = float(((target[hold] - mean_guess) ** 2).mean())
    by_k = {k: float(_prefix_mse(prefixes, held, target[hold], k).mean())
            for k in p.ks_eval}
    return EncoderMetrics(epochs=p.regression_epochs, best_epoch=p.best_epoch,
                          holdout_mse=float(torch.tensor(list(by_k.values())).mean()),
                          mean_embedding_mse=mean_mse, mse_by_k=by_k,
                          seconds=p.seconds + seconds,
                          regression_nll=None if tuned is None else tuned[0],
                          holdout_nll=None if tuned is None else tuned[1],
                          likelihood_epochs=0 if tuned is None else tuned[2])


def finish_embedding_encoder(result: EncoderResult, model: GameModel,
                             log: Callable[[str], None] | None = None) -> EncoderResult:
    """Run the likelihood fine-tuning that :func:`train_embedding_encoder` deferred
    (``finetune=False``), from the regression's state and random stream, and set the
    encoder's residual scale and metrics as a single call would. A result with nothing
    pending is returned as it is."""
    if result.pending is None:
        return result
    return _finish(result.encoder, model, log, result.pending)


def _finish(enc: EmbeddingEncoder, model: GameModel, log: Callable[[str], None] | None,
            p: _Pending) -> EncoderResult:
    s = p.settings
    start = time.perf_counter()
    tuned = None
    if s.likelihood_epochs > 0:
        gen = torch.Generator()
        gen.set_state(p.generator_state)
        from madg.learn.game_encoder_tune import likelihood_finetune

        tuned = likelihood_finetune(enc, model, p.train, p.states,
                                    p.target, p.fit, p.hold, p.ks_eval, s, gen, log)
    metrics = _metrics(enc, p, tuned, time.perf_counter() - start)
    if log:
        log(f"encoder: held-out mse {metrics.holdout_mse:.4f} against the mean embedding's "
            f"{metrics.mean_embedding_mse:.4f} (epoch {p.best_epoch + 1} of "
            f"{p.regression_epochs}, {metrics.seconds:.0f} s)"
            + ("" if tuned is None else f"; held-out nll {tuned[1]:.4f} after likelihood "
               f"fine-tuning ({tuned[0]:.4f} by regression)"))
    enc.eval()
    return EncoderResult(encoder=enc, metrics=metrics)


def encoder_state(enc: EmbeddingEncoder) -> dict[str, Any]:
    """The encoder as plain dicts and tensors (for ``torch.load(weights_only=True)``)."""
    return {"config": enc.config(),
            "state": {k: v.detach().cpu() for k, v in enc.state_dict().items()}}


def encoder_from_state(state: dict[str, Any]) -> EmbeddingEncoder:
    """Rebuild an encoder written by :func:`encoder_state`."""
    c = dict(state["config"])
    c["position"] = tuple(c["position"])
    enc = EmbeddingEncoder(**c)
    enc.load_state_dict(state["state"])
    enc = enc.to(state["state"]["state_mean"].dtype)
    enc.eval()
    return enc


def metrics_dict(m: EncoderMetrics) -> dict[str, Any]:
    return asdict(m)
