"""The embedding encoder's fine-tuning through the learned game
(:func:`madg.learn.game_encoder.train_embedding_encoder`, ``likelihood_epochs``): the
encoder trained further by the learned game's equilibrium likelihood of each training
episode's whole demonstration, with the game's networks frozen."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.learn.game_cost import anchors_of
from madg.learn.game_encoder import EmbeddingEncoder, EncoderSettings, PrefixEmbeddings
from madg.learn.game_likelihood import game_log_likelihood

if TYPE_CHECKING:
    from madg.learn.game_train import GameModel


def likelihood_finetune(enc: EmbeddingEncoder, model: GameModel, train: Dataset,
                        states: Tensor, target: Tensor, fit: Tensor, hold: Tensor,
                        ks_eval: list[int], s: EncoderSettings, gen: torch.Generator,
                        log: Callable[[str], None] | None) -> tuple[float, float, int] | None:
    """Fine-tune ``enc`` by the equilibrium likelihood of each fit episode's whole
    demonstration with e = enc(prefix of k+1 steps), random k, plus ``likelihood_weight``
    times the regression term; the game's networks frozen. Keeps the epoch of the best
    held-out NLL (the regression's state included). Returns (NLL before, after, epochs
    run), or None where the data has no controls to score."""
    controls = model.observed_controls(train.states.to(states.device), train.controls,
                                       train.dynamics)
    if controls is None:
        if log:
            log("encoder: no controls to score: likelihood fine-tuning skipped")
        return None
    u = controls.float().to(states.device)
    goals = (train.params["goal"].float().to(states.device)
             if model.settings.goal_conditioned else None)
    T, N, m = u.shape[1], u.shape[2], u.shape[3]
    jac, tau = model.jacobians(), model.settings.temperature
    kmin, kmax = enc.min_observed, enc.max_observed

    prefixes = PrefixEmbeddings(enc, states)

    def nll(idx: Tensor, k: int) -> tuple[Tensor, Tensor]:
        e = prefixes(idx, k)
        lik = game_log_likelihood(model.cost, jac, states[idx], u[idx], e,
                                  None if goals is None else goals[idx], tau,
                                  model.control_noise_std,
                                  anchors_of(model.cost.spec, states[idx]))
        count = int(lik.ok.sum()) * T * N * m
        return -lik.log_prob.sum() / max(count, 1), e

    def holdout_nll() -> float:
        with torch.no_grad():
            return float(sum(float(nll(hold, k)[0]) for k in ks_eval) / len(ks_eval))

    frozen = [p for p in (*model.cost.parameters(),
                          *getattr(model.dynamics, "parameters", lambda: [])())]
    flags = [p.requires_grad for p in frozen]
    for p in frozen:
        p.requires_grad_(False)
    try:
        opt = torch.optim.Adam(enc.parameters(), lr=s.likelihood_lr)
        before = best = holdout_nll()
        best_state = copy.deepcopy(enc.state_dict())
        for epoch in range(s.likelihood_epochs):
            enc.train()
            order = fit[torch.randperm(fit.numel(), generator=gen).to(fit.device)]
            for chunk in torch.split(order, s.likelihood_batch):
                k = int(torch.randint(kmin, kmax + 1, (1,), generator=gen))
                lik_loss, e = nll(chunk, k)
                loss = lik_loss + s.likelihood_weight * ((e - target[chunk]) ** 2).mean()
                if not torch.isfinite(loss):
                    continue
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gn = torch.nn.utils.clip_grad_norm_(list(enc.parameters()), 1.0)
                if torch.isfinite(gn):
                    opt.step()
            enc.eval()
            err = holdout_nll()
            if err < best:
                best, best_state = err, copy.deepcopy(enc.state_dict())
            if log and epoch % 5 == 0:
                log(f"encoder likelihood epoch {epoch}: held-out nll {err:.4f} "
                    f"(regression {before:.4f})")
    finally:
        for p, f in zip(frozen, flags, strict=True):
            p.requires_grad_(f)
    enc.load_state_dict(best_state)
    return before, best, s.likelihood_epochs
