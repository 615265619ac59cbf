"""Prediction by solving the learned game (issue 12, part 3).

For the new agents of each episode: infer their embeddings from the observed steps 0..k,
then solve the learned game from x_k
with :func:`madg.solve.ilq.solve_game` (the full remaining horizon T - k, or a receding
horizon as an option); the mean equilibrium is the prediction.

The embeddings: with the model's amortised encoder (:mod:`madg.learn.game_encoder`, the
default when the model has one) the encoder's embedding of the prefix is both the start
and the mean of a Gaussian prior (scale: the encoder's held-out residuals at this k) of
a short fit by the prefix's equilibrium likelihood; without an encoder (checkpoints
written before it) the start is the most likely of ``candidates`` training embeddings
and the fit is pulled to it by ``prior_weight``. The fit runs on all episodes at once
(networks frozen; each embedding only affects its own episode and Adam is per
coordinate, so this equals fitting them one by one).

The fitting game: the observed prefix is continued by a zero-control rollout of
``pad`` steps (default: to the end of the episode) so that the game expanded around it
has the agents' horizon; only the observed steps' controls are scored. With learned
dynamics and no recorded controls the prefix's controls are the latent controls of the
frozen dynamics (:meth:`GameModel.observed_controls`, closed form).

:class:`GamePredictor` satisfies the evaluation protocol's ``Predictor``:
``predict(observed (E, k+1, N, n), info) -> (E, T-k, N, n)``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import DataError, InvalidValueError, NonFiniteError
from madg.evaluate.protocol import PredictionInfo
from madg.learn.game_cost import anchors_of
from madg.learn.game_likelihood import game_log_likelihood
from madg.learn.game_train import GameModel
from madg.learn.losses import embedding_loss
from madg.solve.ilq import GameSolution, SolverSettings, solve_game


@dataclass(frozen=True)
class GamePredictorSettings:
    """Settings of :class:`GamePredictor`."""

    start: str = "auto"
    """Where the embeddings start: "encoder" (the model's amortised encoder; the fit's
    prior is Gaussian around it), "candidates" (the most likely training embedding,
    pulled to by ``prior_weight``) or "auto" (the encoder when the model has one)."""
    fit_steps: int | None = None
    """Adam steps of the likelihood fit (None: 0 from the encoder, 30 from the
    candidates; 0: the start is the embedding). Crossing val split, k = 10: the encoder
    alone ADE 0.314; + 10 steps under its prior (weight 1) 0.377, (weight 30) 0.321;
    candidates + 30 steps 0.500."""
    encoder_prior: float = 1.0
    """Weight of the encoder's Gaussian prior, 1/2 ||(e - e_enc) / std_k||^2 per agent,
    against the prefix's log-likelihood summed over its k steps (1: the MAP estimate)."""
    fit_lr: float = 0.05
    """Adam learning rate of the fit."""
    embedding_weight: float = 0.1
    """Weight of the embedding loss in the fit (as in training)."""
    candidates: int = 32
    """Training embeddings tried as starting points (per agent the one under which its
    observed controls are most likely is kept); 0 starts every agent from the mean."""
    pad: int | None = 20
    """Steps continuing the prefix in the fitting game (None: to T)."""
    continuation: str = "equilibrium"
    """How the prefix is continued in the fitting game: "equilibrium" (the learned
    game's mean path from x_k with the starting embeddings, solved once) or "zero"
    (a zero-control rollout)."""
    prior_weight: float = 3.0
    """Candidates' start: weight of a pull (||e - e_0||^2) of the fitted embeddings to
    their start (the prefix's likelihood alone over-fits the first steps: crossing val
    ADE 0.630 without, 0.500 at 3, 0.502 at 10)."""
    receding: int | None = None
    """Re-solve every this many steps (None: one solve of the whole remaining horizon)."""
    window: int | None = None
    """Horizon of each receding solve (None: the remaining steps)."""
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(max_iterations=30, tolerance=1e-3))
    """Settings of the learned-game solves."""

    def __post_init__(self) -> None:
        if self.start not in ("auto", "encoder", "candidates"):
            raise InvalidValueError(f"start must be auto, encoder or candidates, got "
                                    f"{self.start!r}")
        if self.fit_steps is not None and self.fit_steps < 0:
            raise InvalidValueError(f"fit_steps must be >= 0, got {self.fit_steps}")


@dataclass
class PredictionReport:
    """Diagnostics of the last call: solves that did not converge, fit losses."""

    not_converged: int = 0
    """Games whose solve did not converge (the closest iterate is their prediction)."""
    solves: int = 0
    """Batched solves (one per call; one per re-solve when receding)."""
    games: int = 0
    """Games solved, over every solve."""
    fit_losses: list[float] = field(default_factory=list)
    nonfinite_embeddings: int = 0
    """Agents whose fitted embedding was not finite (each predicted with the mean
    embedding instead)."""

    def unconverged_line(self) -> str | None:
        """One line on the solves that did not converge and the embeddings that were not
        finite, None where all solves converged and every embedding was finite."""
        parts = []
        if self.not_converged:
            parts.append(f"{self.not_converged} of {self.games} prediction solves did not "
                         "converge (each predicts the iterate closest to an equilibrium)")
        if self.nonfinite_embeddings:
            parts.append(f"{self.nonfinite_embeddings} agents' fitted embeddings were not "
                         "finite (each predicted with the mean embedding)")
        return "; ".join(parts) or None


def _tile(t: Tensor, c: int) -> Tensor:
    """c copies of a batch (B, ...) one after the other: (c B, ...)."""
    return t.repeat(c, *([1] * (t.ndim - 1)))


@contextmanager
def _frozen(*modules: object) -> Iterator[None]:
    """Parameters of the given modules without gradients for the duration."""
    params = [p for m in modules if isinstance(m, torch.nn.Module) for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(params, flags, strict=True):
            p.requires_grad_(f)


class GamePredictor:
    """Predict by fitting embeddings on steps 0..k and solving the learned game.

    Args:
        model: the trained learned game.
        settings: prediction settings.
        data: the evaluated data set, for its goals in the goal-conditioned mode (found
            by ``info.episodes``).
    """

    def __init__(self, model: GameModel, settings: GamePredictorSettings | None = None,
                 data: Dataset | None = None) -> None:
        self.model = model
        self.settings = settings or GamePredictorSettings()
        self.data = data
        self.report = PredictionReport()

    def _goals(self, info: PredictionInfo) -> Tensor | None:
        if not self.model.cost.spec.goal_conditioned:
            return None
        if self.data is None or "goal" not in self.data.params:
            raise DataError("the goal-conditioned learned game needs the data's goals: pass "
                            "data= to GamePredictor")
        return self.data.params["goal"][info.episodes].float()

    def fit_embeddings(self, observed: Tensor, info: PredictionInfo,
                       goals: Tensor | None = None) -> Tensor:
        """Embeddings (E, N, d) of the agents of observed states (E, k+1, N, n)."""
        model, s = self.model, self.settings
        E, k1, N, n = observed.shape
        k = k1 - 1
        x = observed.float()
        anchors = anchors_of(model.cost.spec, x)
        dyn = model.dynamics
        controls = model.observed_controls(observed, info.controls, info.dynamics)
        if controls is None:
            raise DataError(f"no controls for the observed steps and dynamics "
                            f"{info.dynamics!r} that cannot be inverted")
        use_encoder = self.uses_encoder()
        steps = s.fit_steps if s.fit_steps is not None else (0 if use_encoder else 30)
        prior_std = None
        if use_encoder:
            assert model.encoder is not None
            with torch.no_grad():
                e0 = model.encoder(x).float()
            prior_std = model.encoder.prior_std(k).to(e0)
            if steps == 0:
                return e0
        else:
            e0 = model.mean_embedding().expand(E, N, -1).clone()
        pad = info.steps if s.pad is None else min(s.pad, info.steps)
        zero_u = x.new_zeros(E, pad, N, model.control_dim)
        with torch.no_grad():  # the zero-control continuation of the prefix
            xs = [x[:, -1]]
            zero = x.new_zeros(E, N, model.control_dim)
            for _ in range(pad):
                xs.append(dyn(xs[-1], zero))
            tail = torch.stack(xs[1:], dim=1) if pad else x[:, :0]
        tail_u = zero_u
        xfit = torch.cat([x, tail], dim=1)
        u_fixed = torch.cat([controls.float(), tail_u], dim=1)
        if not use_encoder and s.candidates > 0:
            e0 = self._best_candidates(xfit, u_fixed, k, goals, e0, anchors)
        if s.continuation == "equilibrium" and pad > 0:
            sol = self.solve(x[:, -1], e0, pad, goals, anchors)
            tail = sol.states[:, 1:].reshape(E, pad, N, n).float()
            tail_u = sol.controls.reshape(E, pad, N, -1).float()
            xfit = torch.cat([x, tail], dim=1)
        e = e0.clone().requires_grad_(True)
        opt = torch.optim.Adam([e], lr=s.fit_lr)
        cost = model.cost
        self.report.fit_losses = []
        with _frozen(cost, dyn):
            for _ in range(steps):
                u = torch.cat([controls.float(), tail_u], dim=1)
                lik = game_log_likelihood(cost, dyn.jacobians,  # type: ignore[attr-defined]
                                          xfit, u, e, goals, model.settings.temperature,
                                          model.control_noise_std, anchors)
                lp = lik.log_prob[:, :k]
                count = max(int(lik.ok.sum()) * k * N, 1)
                loss = -lp.sum() / count + s.embedding_weight * embedding_loss(e)[0]
                if prior_std is not None:  # the encoder's Gaussian prior, per step
                    z = (e - e0) / prior_std
                    loss = loss + s.encoder_prior * 0.5 * (z ** 2).sum(-1).mean() / max(k, 1)
                elif s.prior_weight > 0:
                    loss = loss + s.prior_weight * ((e - e0) ** 2).sum(-1).mean()
                if not torch.isfinite(loss):
                    break
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.report.fit_losses.append(float(loss.detach()))
        return e.detach()

    def _finite(self, e: Tensor) -> Tensor:
        """Embeddings (E, N, d) with each non-finite row replaced by the mean embedding
        (counted in the report); NonFiniteError where the model's own is not finite."""
        bad = ~torch.isfinite(e).all(-1)
        if not bool(bad.any()):
            return e
        mean = self.model.mean_embedding().to(e)
        if not bool(torch.isfinite(mean).all()):
            raise NonFiniteError("the learned game's embeddings are not finite: the model "
                                 "is broken (retrain it)")
        self.report.nonfinite_embeddings += int(bad.sum())
        return torch.where(bad.unsqueeze(-1), mean.expand_as(e), e)

    def uses_encoder(self) -> bool:
        """Whether the embeddings start from the model's encoder (``start`` and whether
        the model has one: a checkpoint without it falls back to the candidates)."""
        has = self.model.encoder is not None
        if self.settings.start == "encoder" and not has:
            raise DataError("start='encoder' asked for, but the model has no embedding "
                            "encoder (train one: madg.learn.game_encoder)")
        return has and self.settings.start != "candidates"

    @torch.no_grad()
    def _best_candidates(self, xfit: Tensor, u: Tensor, k: int, goals: Tensor | None,
                         e0: Tensor, anchors: Tensor | None = None) -> Tensor:
        """Per agent, the training embedding (of ``candidates`` evenly spaced ones, and
        the mean) under which its observed controls are most likely."""
        model = self.model
        table = model.embeddings.reshape(-1, model.embeddings.shape[-1]).to(e0)
        C = min(self.settings.candidates, table.shape[0])
        cand = table[torch.linspace(0, table.shape[0] - 1, C, device=table.device).long()]
        E, N = e0.shape[:2]
        best = e0.clone()
        lp0 = game_log_likelihood(model.cost, model.jacobians(), xfit, u, e0, goals,
                                  model.settings.temperature, model.control_noise_std,
                                  anchors).log_prob[:, :k].sum(1)
        best_lp = lp0
        chunk = max(1, 400 // max(E, 1))
        for c0 in range(0, C, chunk):
            cs = cand[c0 : c0 + chunk]  # (c, d)
            c = cs.shape[0]
            ec = cs.repeat_interleave(E, 0).unsqueeze(1).expand(c * E, N, -1)
            lp = game_log_likelihood(model.cost, model.jacobians(), _tile(xfit, c), _tile(u, c),
                                     ec, None if goals is None else _tile(goals, c),
                                     model.settings.temperature, model.control_noise_std,
                                     None if anchors is None else _tile(anchors, c),
                                     ).log_prob[:, :k].sum(1)
            lp = lp.reshape(c, E, N)
            for j in range(c):
                better = lp[j] > best_lp
                best_lp = torch.where(better, lp[j], best_lp)
                best = torch.where(better.unsqueeze(-1), cs[j].expand(E, N, -1), best)
        return best

    def solve(self, x0: Tensor, embeddings: Tensor, horizon: int,
              goals: Tensor | None = None, anchors: Tensor | None = None) -> GameSolution:
        """The learned game's equilibrium from joint states x0 (E, N, n) (``anchors``:
        the episodes' first states (E, N, n), for an anchored cost)."""
        E, N, n = x0.shape
        game = self.model.game(embeddings, horizon, goals, anchors)
        with _frozen(self.model.cost, self.model.dynamics):
            sol = solve_game(game, x0.reshape(E, N * n).to(torch.float64), self.settings.solver)
        self.report.solves += 1
        self.report.games += E
        self.report.not_converged += int((~sol.converged).sum())
        return sol

    def predict_from(self, observed: Tensor, embeddings: Tensor, steps: int,
                     goals: Tensor | None = None) -> Tensor:
        """Mean equilibrium states (E, steps, N, n) after the last observed state."""
        E, _, N, n = observed.shape
        s = self.settings
        x0 = observed[:, -1].to(torch.float64)
        anchors = anchors_of(self.model.cost.spec, observed)
        if s.receding is None:
            sol = self.solve(x0, embeddings, steps, goals, anchors)
            return sol.states[:, 1:].reshape(E, steps, N, n)
        out: list[Tensor] = []
        x = x0
        done = 0
        while done < steps:
            horizon = steps - done if s.window is None else min(s.window, steps - done)
            sol = self.solve(x, embeddings, horizon, goals, anchors)
            take = min(s.receding, horizon)
            part = sol.states[:, 1 : take + 1].reshape(E, take, N, n)
            out.append(part)
            x = part[:, -1]
            done += take
        return torch.cat(out, dim=1)

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        self.report = PredictionReport()
        dev = self.model.device  # computed where the model lives, returned where asked
        goals = self._goals(info)
        goals = None if goals is None else goals.to(dev)
        if info.controls is not None:
            info = replace(info, controls=info.controls.to(dev))
        obs = observed.to(dev)
        e = self._finite(self.fit_embeddings(obs, info, goals))
        pred = self.predict_from(obs, e, info.steps, goals)
        return pred.to(device=observed.device, dtype=observed.dtype)
