"""Online embeddings for new agents (paper Sec. VI, benefit 3).

Freeze every network, give each new agent an embedding (the mean of the training
embeddings by default), fit the embeddings to the first k observed steps of its
episode with the training loss, then predict the rest by rolling the model out from
step k. All episodes and agents are fitted at once: each embedding only influences its
own episode's loss, and Adam's update is per coordinate, so this is the same as
fitting them one by one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import DataError, InvalidValueError
from madg.learn.config import LossConfig
from madg.learn.losses import compute_losses
from madg.learn.model import MADGModel
from madg.learn.windows import Batch, Episodes, check_compatible, gather, prepare, window_starts


@dataclass(frozen=True)
class Adaptation:
    """Fitted embeddings and predictions of a set of episodes.

    Attributes:
        embeddings: (E, N, d) fitted (or known) embeddings.
        initial: (E, N, d) the embeddings fitting started from.
        fitted: (E, N) bool, which agents were fitted (False: embedding known).
        observed: k, the steps observed.
        predicted: (E, T+1, N, n): the data for steps 0..k, then the model's rollout.
        predicted_initial: (E, T+1, N, n): the same with the initial embeddings.
        states: (E, T+1, N, n) the data.
        losses: (steps,) the fitting loss per step.
    """

    embeddings: Tensor
    initial: Tensor
    fitted: Tensor
    observed: int
    predicted: Tensor
    predicted_initial: Tensor
    states: Tensor
    losses: Tensor

    def errors(self, initial: bool = False) -> dict[str, float]:
        """ADE (mean position error over the predicted steps k+1..T, agents and
        episodes) and FDE (at T) of the prediction (or of the initial embeddings')."""
        pred = self.predicted_initial if initial else self.predicted
        return prediction_errors(pred, self.states, self.observed)


def position_errors(predicted: Tensor, states: Tensor) -> Tensor:
    """Euclidean position error (..., T+1, N) (positions are state entries 0, 1)."""
    d = predicted[..., :2] - states[..., :2]
    return torch.sqrt((d * d).sum(-1))


def prediction_errors(predicted: Tensor, states: Tensor, observed: int) -> dict[str, float]:
    err = position_errors(predicted, states)[:, observed + 1 :]
    if err.numel() == 0:
        return {"ade": float("nan"), "fde": float("nan")}
    return {"ade": float(err.mean()), "fde": float(err[:, -1].mean())}


def initial_embeddings(model: MADGModel, slots: Tensor, init: str = "mean") -> Tensor:
    """(E, N, d): the table's row for agents that have one, else the mean embedding
    (``init="mean"``) or zeros."""
    table = model.embeddings.weight.detach()
    fill = table.mean(0) if init == "mean" else torch.zeros_like(table[0])
    if init not in ("mean", "zeros"):
        raise InvalidValueError(f"unknown embedding init {init!r}; choose 'mean' or 'zeros'")
    emb = fill.expand(*slots.shape, -1).clone()
    known = slots >= 0
    if known.any():
        emb[known] = table[slots[known]]
    return emb


def adaptation_loss(loss: LossConfig, terms: str = "all") -> LossConfig:
    """The loss new agents' embeddings are fitted with: ``"all"``, the training loss
    itself (default), or ``"prediction"``, its dynamics, acceleration and embedding
    terms without the ECE terms (safer with a CostNet that is unreliable far from the
    training embeddings, where a fit starts, e.g. the "mlp" form)."""
    if terms == "all":
        return loss
    if terms != "prediction":
        raise InvalidValueError(f"unknown adaptation terms {terms!r}; choose 'prediction' or 'all'")
    return replace(loss, ece=0.0, entropy=0.0)


def fit_embeddings(
    model: MADGModel,
    episodes: Episodes,
    init: Tensor,
    mask: Tensor,
    loss: LossConfig,
    steps: int,
    lr: float,
    observed: int,
    restarts: int = 0,
    seed: int = 0,
) -> tuple[Tensor, Tensor]:
    """Fit the embeddings ``init`` (E, N, d) where ``mask`` (E, N) is True, networks
    frozen, to the windows inside steps 0..observed of every episode, with the loss
    ``loss``; returns the embeddings and the loss per step.

    With ``restarts`` R > 0 the fit also starts from R random rows of the embedding
    table (seeded), all in one batch, and each episode keeps the start whose fit
    predicts its observed steps best."""
    if steps < 0 or not 0 < lr < math.inf:
        raise InvalidValueError(f"the adaptation (embedding fit) needs steps >= 0 and a "
                                f"finite lr > 0, got steps {steps}, lr {lr}")
    emb = init.detach().clone()
    if steps == 0 or not bool(mask.any()):
        return emb, emb.new_zeros(0)
    if observed < 1 or observed > episodes.horizon:
        raise DataError(f"observed steps k={observed} must be in 1..{episodes.horizon}")
    E = episodes.num_episodes
    R = max(0, int(restarts))
    if R:
        table = model.embeddings.weight.detach()
        g = torch.Generator().manual_seed(seed)
        rows = torch.randint(0, table.shape[0], (R, *emb.shape[:2]), generator=g)
        starts = table[rows.to(table.device)]  # (R, E, N, d)
        keep_mask = mask.unsqueeze(0).unsqueeze(-1)
        starts = torch.where(keep_mask, starts, emb.unsqueeze(0))
        emb = torch.cat([emb.unsqueeze(0), starts]).reshape((R + 1) * E, *emb.shape[1:])
        episodes = _repeat(episodes, R + 1)
        mask = mask.repeat(R + 1, 1)
    L = min(loss.rollout_steps, observed)
    t_min = 1 if model.velocity(episodes.states[:1, :1]) is None and observed > L else 0
    ep, t0 = window_starts(episodes.num_episodes, episodes.horizon, L, t_min, observed,
                           device=emb.device)
    batch = gather(episodes, ep, t0, L)
    cfg = loss if loss.rollout_steps == L else replace(loss, rollout_steps=L)
    param = emb.requires_grad_(True)
    opt = torch.optim.Adam([param], lr=lr)
    keep = mask.unsqueeze(-1).to(emb.dtype)
    history = []
    was_training = model.training
    model.eval()
    try:
        for _ in range(steps):
            out = compute_losses(model, batch, param[ep], cfg)
            # Each episode's mean loss: the embeddings do not compete for step size.
            total = out.total * episodes.num_episodes
            (grad,) = torch.autograd.grad(total, [param])
            param.grad = grad * keep
            opt.step()
            history.append(out.total.detach())
    finally:
        model.train(was_training)
    fitted = param.detach()
    if R:
        score = _prefix_error(model, batch, fitted[ep], ep, episodes.num_episodes)
        best = score.reshape(R + 1, E).argmin(0)  # (E,)
        fitted = fitted.reshape(R + 1, E, *fitted.shape[1:])[best, torch.arange(E)]
    return fitted, torch.stack(history)


def _repeat(episodes: Episodes, k: int) -> Episodes:
    rep = [1] * (episodes.states.ndim - 1)
    return Episodes(
        states=episodes.states.repeat(k, *rep),
        controls=None if episodes.controls is None else episodes.controls.repeat(k, *rep),
        slots=episodes.slots.repeat(k, 1), index=episodes.index.repeat(k),
    )


@torch.no_grad()
def _prefix_error(model: MADGModel, batch: Batch, emb: Tensor, ep: Tensor, E: int) -> Tensor:
    """Per-episode mean normalised one-step prediction error of the windows (E,)."""
    x = batch.states[:, 0]
    pred = model.step(x, model.controls(x, emb))
    err = (((pred - batch.states[:, 1]) / model.delta_std) ** 2).sum(-1).mean(-1)  # (W,)
    total = err.new_zeros(E).index_add_(0, ep, err)
    count = err.new_zeros(E).index_add_(0, ep, torch.ones_like(err))
    return total / count


@torch.no_grad()
def predict(model: MADGModel, states: Tensor, embeddings: Tensor, observed: int,
            ahead: int | None = None) -> Tensor:
    """(E, observed + ahead + 1, N, n): the data for steps 0..observed, then the model's
    mean rollout of ``ahead`` steps (default to the end of ``states``, T - observed) from
    step ``observed`` with embeddings (E, N, d)."""
    if ahead is None:
        ahead = states.shape[1] - 1 - observed
    roll, _ = model.rollout(states[:, observed], embeddings, ahead)
    return torch.cat([states[:, :observed], roll], dim=1)


def adapt(
    model: MADGModel,
    data: Dataset,
    observed: int = 10,
    steps: int = 100,
    lr: float = 0.05,
    loss: LossConfig | None = None,
    init: str = "mean",
    refit_known: bool = False,
    terms: str = "all",
    restarts: int = 0,
    seed: int = 0,
) -> Adaptation:
    """Fit embeddings for the agents of ``data`` on the first ``observed`` steps of
    each episode (networks frozen) and predict the rest.

    Agents the model already has an embedding for (a known identity, or an agent index
    in index mode) keep it unless ``refit_known``. ``loss`` is the training loss (the
    run's ``config.loss``); default the paper's weights. ``terms`` selects the fitting
    loss (see :func:`adaptation_loss`), ``restarts`` extra random starts (see
    :func:`fit_embeddings`).
    """
    check_compatible(model.spec, data, model.any_agents)
    model.check_agents(data.num_agents)
    if not 1 <= observed < data.horizon:
        raise DataError(f"observed steps k={observed} must be in 1..{data.horizon - 1} "
                        f"(episodes have {data.horizon} steps)")
    p = next(model.parameters())
    episodes = prepare(data, model.spec, False, p.dtype, p.device)
    return adapt_episodes(model, episodes, observed, data.horizon - observed, steps, lr, loss,
                          init, refit_known, terms, restarts, seed)


def adapt_episodes(
    model: MADGModel,
    episodes: Episodes,
    observed: int,
    ahead: int,
    steps: int = 100,
    lr: float = 0.05,
    loss: LossConfig | None = None,
    init: str = "mean",
    refit_known: bool = False,
    terms: str = "all",
    restarts: int = 0,
    seed: int = 0,
) -> Adaptation:
    """:func:`adapt` on prepared episodes whose steps 0..``observed`` are all it reads
    (they may end there): fit the embeddings, predict ``ahead`` steps from step k."""
    init_emb = initial_embeddings(model, episodes.slots, init)
    mask = torch.ones_like(episodes.slots, dtype=torch.bool) if refit_known else episodes.slots < 0
    emb, history = fit_embeddings(model, episodes, init_emb, mask,
                                  adaptation_loss(loss or LossConfig(), terms), steps, lr,
                                  observed, restarts, seed)
    return Adaptation(
        embeddings=emb,
        initial=init_emb,
        fitted=mask,
        observed=observed,
        predicted=predict(model, episodes.states, emb, observed, ahead),
        predicted_initial=predict(model, episodes.states, init_emb, observed, ahead),
        states=episodes.states,
        losses=history,
    )
