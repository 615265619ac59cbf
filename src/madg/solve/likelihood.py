"""The equilibrium likelihood of demonstrations (Laplace approximation, multi-agent ECE).

Expand the game around a demonstration (x_bar, u_bar) as nominal and solve that LQ game
once (no iLQ iterations). Its ECE policies are du_{i,t} ~ N(-P_{i,t} dx_t - a_{i,t},
Sigma_{i,t}), Sigma_{i,t} = tau (S^{ii}_t)^{-1}, so in absolute coordinates agent i plays
u_{i,t} ~ N(u_bar_{i,t} - P_{i,t} dx_t - a_{i,t}, Sigma_{i,t}). The demonstration has
dx = 0, du = 0, and its log-density per agent and step is

    log p_{i,t} = -1/(2 tau) a_{i,t}' S^{ii}_t a_{i,t} + 1/2 log det S^{ii}_t
                  - m_i/2 log(2 pi tau)

(Levine & Koltun, "Continuous inverse optimal control with locally optimal examples",
ICML 2012, in the multi-agent ECE form of /work reference note ``inverse-games.md`` Sec. 1).
It is exact for LQ games (Gaussian ECE policies) and differentiable in every cost and
dynamics parameter: the expansion and the LQ solve run in torch
(:mod:`madg.solve.differentiable`). The PSD projection, control floor and state shift are
the forward solver's (:class:`madg.solve.SolverSettings`), so gradients are those of the
regularised objective.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from madg.errors import InvalidTypeError, InvalidValueError, NonFiniteError, ShapeError
from madg.game.dynamics import invert_controls
from madg.game.game import Game
from madg.solve.differentiable import differentiable_expansion, solve_regularized
from madg.solve.ilq import SolverSettings


@dataclass(frozen=True)
class EquilibriumLikelihood:
    """Each agent's log-likelihood of its demonstrated controls under the ECE policies of
    the game's LQ approximation around the demonstration.

    Attributes:
        log_prob: (B, T, N) log-density of agent i's control at step t (0 where not ok).
        ok: (B,) the LQ approximation is well-posed (finite expansion, every agent's
            own-control Hessian positive definite after the forward solver's shift, a
            nonsingular coupled system). Games that are not ok carry log_prob = 0 and no
            gradient: exclude or penalise them, never read them as likely.
        offsets: (B, T, M) a: the ECE mean control is u_bar - a on the demonstration
            (a = 0 where the demonstration satisfies every agent's first-order condition).
        mean_controls: (B, T, M) the ECE mean controls u_bar - a.
        precisions: (B, T, M, M) block-diagonal S^{ii} (per-agent blocks); the
            covariance is temperature * inverse.
        shift: (B,) the state shift mu the forward solver's rule used per game.
        temperature: the ECE temperature tau.
    """

    log_prob: Tensor
    ok: Tensor
    offsets: Tensor
    mean_controls: Tensor
    precisions: Tensor
    shift: Tensor
    temperature: float

    def __post_init__(self) -> None:
        b, T, N = self.log_prob.shape
        if self.ok.shape != (b,) or self.offsets.shape[:2] != (b, T):
            raise ShapeError("EquilibriumLikelihood fields disagree on (B, T)")

    @property
    def per_game(self) -> Tensor:
        """(B,) total log-likelihood of each demonstration (0 where not ok)."""
        return self.log_prob.sum((1, 2))

    @property
    def per_agent(self) -> Tensor:
        """(B, N) each agent's total log-likelihood."""
        return self.log_prob.sum(1)


def demonstration_controls(game: Game, states: Tensor) -> Tensor:
    """Controls (B, T, M) that reproduce joint states (B, T+1, n) under the agents'
    built-in dynamics, via :func:`madg.game.dynamics.invert_controls` (the one inversion;
    unicycle headings unwrapped). Raises InvalidValueError for dynamics that are not built
    in (their controls are latent)."""
    if states.ndim != 3 or states.shape[-1] != game.state_dim:
        raise ShapeError(
            f"states must be (B, T+1, n={game.state_dim}), got {tuple(states.shape)}"
        )
    parts = []
    for agent, xs in zip(game.agents, game.state_slices, strict=True):
        name = getattr(agent.dynamics, "name", None)
        u = None if name is None else invert_controls(
            states[..., xs].unsqueeze(-2), str(name), game.dt
        )
        if u is None:
            raise InvalidValueError(
                f"controls of {type(agent.dynamics).__name__} dynamics cannot be recovered "
                "from states (only built-in models invert); pass the controls"
            )
        parts.append(u.squeeze(-2))
    return torch.cat(parts, dim=-1)


def equilibrium_log_likelihood(
    game: Game,
    states: Tensor,
    controls: Tensor | None = None,
    temperature: float | None = None,
    settings: SolverSettings | None = None,
) -> EquilibriumLikelihood:
    """Log-likelihood of demonstrations under the ECE of the game's LQ approximation.

    Args:
        game: the game (params batch-first with batch B or 1); any parameter tensor,
            ``nn.Module`` cost or dynamics parameter may require gradients.
        states: (B, T+1, n) demonstrated joint states (the layout of GameSolution).
        controls: (B, T, M) demonstrated joint controls; None inverts the built-in
            dynamics (:func:`demonstration_controls`).
        temperature: ECE temperature tau > 0 (default ``settings.temperature``).
        settings: the forward solver's settings, whose convexify, control_regularization,
            state_regularization and max_regularization_increases are applied.

    Returns:
        The per-agent, per-step :class:`EquilibriumLikelihood`.
    """
    settings = settings or SolverSettings()
    tau = settings.temperature if temperature is None else float(temperature)
    if not tau > 0:
        raise InvalidValueError(f"the likelihood needs a temperature > 0, got {tau}")
    T, n, M = game.horizon, game.state_dim, game.control_dim
    for name, v in (("states", states), ("controls", controls)):
        if v is not None and not (isinstance(v, Tensor) and v.is_floating_point()):
            raise InvalidTypeError(f"demonstration {name} must be a floating-point tensor, "
                                   f"got {getattr(v, 'dtype', type(v).__name__)}")
    # one dtype for the demonstrations and the game's parameters (float32 data of a
    # float64 game are scored in float64)
    dtype = states.dtype
    for p in game.params:
        for v in p.values():
            if isinstance(v, Tensor) and v.is_floating_point():
                dtype = torch.promote_types(dtype, v.dtype)
    states = states.to(dtype)
    controls = None if controls is None else controls.to(dtype)
    if states.ndim != 3 or tuple(states.shape[1:]) != (T + 1, n):
        raise ShapeError(
            f"states must be (B, T+1={T + 1}, n={n}), got {tuple(states.shape)}"
        )
    if controls is None:
        controls = demonstration_controls(game, states)
    if tuple(controls.shape) != (states.shape[0], T, M):
        raise ShapeError(
            f"controls must be (B={states.shape[0]}, T={T}, M={M}), got {tuple(controls.shape)}"
        )
    if not (torch.isfinite(states).all() and torch.isfinite(controls).all()):
        raise NonFiniteError("demonstration states or controls contain NaN or inf")
    gb = game.batch_size
    if gb not in (1, states.shape[0]):
        raise ShapeError(f"the game's params have batch {gb}, the data {states.shape[0]}")
    lq, bad = differentiable_expansion(game, states, controls, settings)
    reg = solve_regularized(lq, settings, tau)
    sol = reg.solution
    ok = reg.ok & ~bad
    own, a = sol.own_hessian, sol.a  # (B, T, M, M), (B, T, M)
    # Safe values where not ok, so neither the value nor its gradient is NaN.
    keep = ok.view(-1, 1, 1)
    eye = torch.eye(M, dtype=own.dtype, device=own.device)
    own_s = torch.where(keep.unsqueeze(-1), own, eye)
    a_s = torch.where(keep, a, torch.zeros_like(a))
    terms = []
    for us in game.control_slices:
        S = own_s[..., us, us]
        L, info = torch.linalg.cholesky_ex(S)
        a_i = a_s[..., us]
        quad = (a_i.unsqueeze(-2) @ S @ a_i.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        logdet = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
        m = us.stop - us.start
        terms.append(-0.5 * quad / tau + 0.5 * logdet - 0.5 * m * math.log(2 * math.pi * tau))
    log_prob = torch.stack(terms, dim=-1)
    log_prob = torch.where(ok.view(-1, 1, 1), log_prob, torch.zeros_like(log_prob))
    return EquilibriumLikelihood(
        log_prob=log_prob,
        ok=ok,
        offsets=a,
        mean_controls=controls - a,
        precisions=own,
        shift=reg.shift,
        temperature=tau,
    )
