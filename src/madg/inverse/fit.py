"""Inverse games with known features: fit each agent's private goal and weights per episode
from the first k + 1 observed steps.

Per episode the unknowns are theta_i = (g_i, log w_i) of every agent (weights positive
through the log; fixed weights of the scenario, such as the crossing's control effort,
stay fixed and fix the cost's scale against the temperature). Two losses:

* ``likelihood`` (full states observed, no step missing): the negative equilibrium
  log-likelihood of the demonstrated controls (recovered by inverting the dynamics) under
  the ECE of the game's LQ approximation around the observed prefix
  (:func:`madg.solve.likelihood.equilibrium_log_likelihood`), on the game truncated to
  the observed k steps (when k < T the truncation biases the plan: the agents plan over
  T steps, the truncated game over k);
* ``path`` (positions only, missing steps, or any k): the squared distance between the
  observed coordinates and the equilibrium mean path of the full game from the observed
  initial state, divided by the noise variance (Li et al., AAMAS 2023), with gradients
  of the equilibrium by implicit differentiation (:mod:`madg.solve.implicit`).

Both add a weak Gaussian prior on log w around the prior mean. Batched over episodes and
over several starts per episode (goals guessed ahead of the last observed position, at
several distances along the observed heading); Adam steps; the start with the lowest loss
wins. :func:`update_online` continues a fit from its estimates when a new step arrives.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from madg.errors import InvalidValueError, NonFiniteError, ShapeError
from madg.game.game import Game
from madg.solve.ilq import GameSolution, SolverSettings, solve_game
from madg.solve.likelihood import equilibrium_log_likelihood
from madg.solve.simulate import window_game

#: builds the batch of B games from weights (B, N, K) and goals (B, N, 2).
GameBuilder = Callable[[Tensor, Tensor], Game]

LOSSES = ("auto", "likelihood", "path")


@dataclass(frozen=True)
class InverseSettings:
    """Settings of :func:`fit_private_parameters`."""

    loss: str = "auto"
    """"likelihood", "path" or "auto" (the likelihood when full states are observed with
    no step missing and k = T, else the path distance)."""
    starts: int = 4
    """Starts per episode (goal guesses at ``start_distances`` ahead of the last position)."""
    start_distances: tuple[float, ...] = (0.5, 2.0, 4.0, 6.0)
    """Distances (m) of the goal guesses along the observed heading from the last observed
    position (the first ``starts`` are used; cycled if fewer)."""
    steps: int = 60
    """Adam steps per fit."""
    learning_rate: float = 0.1
    """Adam step size (on goals in metres and log-weights)."""
    noise: float = 0.05
    """Observation noise standard deviation (m) of the path loss."""
    prior_scale: float = 1.0
    """Standard deviation of the Gaussian prior on each log-weight around the prior mean."""
    temperature: float = 0.2
    """ECE temperature of the likelihood (the data's)."""
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(tolerance=1e-6, max_iterations=50)
    )
    """Solver settings of the equilibrium solves of the path loss."""

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise InvalidValueError(f"unknown loss {self.loss!r}; choose {', '.join(LOSSES)}")
        if self.starts < 1 or self.steps < 0 or not self.learning_rate > 0:
            raise InvalidValueError("starts must be >= 1, steps >= 0, learning_rate > 0")
        if not self.noise > 0 or not self.prior_scale > 0 or not self.temperature > 0:
            raise InvalidValueError("noise, prior_scale and temperature must be > 0")


@dataclass(frozen=True)
class InverseResult:
    """Per-episode estimates of every agent's private parameters.

    Attributes:
        goals: (E, N, 2) estimated goals.
        weights: (E, N, K) estimated weights (the fitted ones; fixed ones as given).
        loss: (E,) the final loss of the best start (per observed agent-step).
        start_losses: (E, S) the final loss of every start.
        converged: (E,) the equilibrium at the estimates converged (path loss), or the LQ
            approximation was well-posed at every step (likelihood); False marks an
            estimate not to trust.
        loss_kind: "likelihood" or "path".
        observed: k.
        seconds: wall-clock time of the fit.
    """

    goals: Tensor
    weights: Tensor
    loss: Tensor
    start_losses: Tensor
    converged: Tensor
    loss_kind: str
    observed: int
    seconds: float


def _check_observations(obs: Tensor, game_n: int, N: int, T: int) -> tuple[str, Tensor]:
    """Validate observations (E, k+1, N, d), d = n (full states) or 2 (positions)."""
    if obs.ndim != 4:
        raise ShapeError(f"observations must be (E, k+1, N, d), got {tuple(obs.shape)}")
    E, k1, n_agents, d = obs.shape
    if n_agents != N:
        raise ShapeError(f"observations have {n_agents} agents, the scenario's game {N}")
    if d not in (2, game_n):
        raise ShapeError(
            f"observations must hold positions (d=2) or full states (d={game_n}), got d={d}"
        )
    k = k1 - 1
    if not 1 <= k <= T:
        raise InvalidValueError(f"observed k must satisfy 1 <= k <= T={T}, got {k}")
    if torch.isinf(obs).any():
        raise NonFiniteError("observations contain inf (mark missing values with NaN)")
    observed = torch.isfinite(obs).all(-1)  # (E, k+1, N)
    if not bool(observed[:, :2].all()):
        raise InvalidValueError(
            "steps 0 and 1 must be observed for every agent (the initial state needs them)"
        )
    return ("states" if d == game_n else "positions"), observed


def initial_state(obs: Tensor, dt: float, dynamics: str) -> Tensor:
    """Joint initial states (E, N n) from observations (E, k+1, N, d): the observed state,
    or from positions the finite-difference velocity of steps 0 and 1 (exact for the
    forward-Euler double integrator without noise; unicycle: speed and heading)."""
    if obs.shape[-1] != 2:
        return obs[:, 0].reshape(obs.shape[0], -1)
    p0, p1 = obs[:, 0], obs[:, 1]
    v = (p1 - p0) / dt
    if dynamics == "unicycle":
        speed = v.norm(dim=-1, keepdim=True)
        head = torch.atan2(v[..., 1:2], v[..., 0:1])
        x = torch.cat([p0, speed, head], -1)
    else:
        x = torch.cat([p0, v], -1)
    return x.reshape(obs.shape[0], -1)


def _goal_guesses(obs: Tensor, observed: Tensor, distances: list[float]) -> Tensor:
    """(E, S, N, 2) goals ahead of each agent's last observed position along its heading."""
    pos = obs[..., :2]
    E, k1, N, _ = pos.shape
    t = torch.arange(k1).view(1, k1, 1).expand(E, k1, N)
    last = torch.where(observed, t, torch.full_like(t, -1)).amax(1)  # (E, N)
    p_last = pos.gather(1, last.view(E, 1, N, 1).expand(E, 1, N, 2)).squeeze(1)
    first = pos[:, 0]
    heading = p_last - first
    norm = heading.norm(dim=-1, keepdim=True)
    heading = torch.where(norm > 1e-6, heading / norm.clamp(min=1e-12), torch.zeros_like(heading))
    d = torch.tensor(distances, dtype=obs.dtype).view(1, -1, 1, 1)
    return p_last.unsqueeze(1) + d * heading.unsqueeze(1)


def _prior(logw: Tensor, mean_log: Tensor, scale: float, free: Tensor) -> Tensor:
    """(B,) the weak prior's negative log-density on the free log-weights."""
    z = (logw - mean_log) / scale
    return 0.5 * (z * z * free).sum((-1, -2))


def fit_private_parameters(
    builder: GameBuilder,
    observations: Tensor,
    dt: float,
    dynamics: str,
    prior_weights: Tensor,
    settings: InverseSettings | None = None,
    fixed: Tensor | None = None,
    initial: tuple[Tensor, Tensor] | None = None,
) -> InverseResult:
    """Fit goals and weights of every agent of E episodes from observations of steps 0..k.

    Args:
        builder: ``builder(weights (B, N, K), goals (B, N, 2)) -> Game`` (horizon T, the
            scenario's known features); B = E times the number of starts.
        observations: (E, k+1, N, d) observed states (d = n) or positions (d = 2);
            NaN marks a missing value (steps 0 and 1 must be observed).
        dt: time step; dynamics: the agents' dynamics name (for the initial state).
        prior_weights: (N, K) or (E, N, K) prior mean of the weights, also the start.
        settings: fit settings.
        fixed: (K,) bool, weights that are not fitted (kept at the prior mean).
        initial: (goals (E, N, 2), weights (E, N, K)) to start from instead of the
            guesses (one start per episode: the online mode).
    """
    settings = settings or InverseSettings()
    t0 = time.perf_counter()
    obs = observations.to(torch.float64)
    E, k1, N, _ = obs.shape
    k = k1 - 1
    probe = builder(prior_weights.expand(E, N, -1)[:1].to(obs), obs.new_zeros(1, N, 2))
    T, n = probe.horizon, probe.state_dim // N
    kind, observed = _check_observations(obs, n, N, T)
    loss_kind = settings.loss
    if loss_kind == "auto":
        full = kind == "states" and bool(observed.all()) and k == T
        loss_kind = "likelihood" if full else "path"
    if loss_kind == "likelihood" and (kind != "states" or not bool(observed.all())):
        raise InvalidValueError(
            "the likelihood needs full states at every observed step (controls are "
            "recovered from consecutive states); use the path loss"
        )
    K = prior_weights.shape[-1]
    w0 = prior_weights.to(obs).expand(E, N, K)
    free = (torch.ones(K, dtype=torch.bool) if fixed is None else ~fixed.bool()).to(obs)
    if initial is None:
        dists = [settings.start_distances[s % len(settings.start_distances)]
                 for s in range(settings.starts)]
        S = settings.starts
        goals0 = _goal_guesses(obs, observed, dists)  # (E, S, N, 2)
        logw0 = w0.log().unsqueeze(1).expand(E, S, N, K)
    else:
        S = 1
        goals0 = initial[0].to(obs).unsqueeze(1)
        logw0 = initial[1].to(obs).clamp(min=1e-8).log().unsqueeze(1)
    B = E * S
    goal = goals0.reshape(B, N, 2).clone().requires_grad_(True)
    logw = logw0.reshape(B, N, K).clone().requires_grad_(True)
    mean_log = w0.log().repeat_interleave(S, 0)
    obs_b = obs.repeat_interleave(S, 0)
    mask_b = observed.repeat_interleave(S, 0)
    x0 = initial_state(obs_b, dt, dynamics)
    opt = torch.optim.Adam([goal, logw], lr=settings.learning_rate)
    warm: GameSolution | None = None
    ok = torch.ones(B, dtype=torch.bool)
    count = (mask_b.sum((1, 2)) * (1 if loss_kind == "path" else 1)).clamp(min=1).to(obs)

    def weights_of(lw: Tensor) -> Tensor:
        return torch.where(free.bool(), lw.exp(), mean_log.exp())

    def loss_of(goal: Tensor, lw: Tensor) -> tuple[Tensor, Tensor, GameSolution | None]:
        game = builder(weights_of(lw), goal)
        prior = _prior(lw, mean_log, settings.prior_scale, free)
        if loss_kind == "likelihood":
            states = obs_b.reshape(B, k1, -1)
            sub = window_game(game, 0, k) if k < game.horizon else game
            lik = equilibrium_log_likelihood(
                sub, states, None, temperature=settings.temperature, settings=settings.solver
            )
            nll = -lik.per_game / (k * N)
            return nll + prior / (k * N), lik.ok, None
        sol = solve_game(game, x0, settings.solver, warm_start=warm)
        pred = sol.states[:, :k1].reshape(B, k1, N, n)
        d = obs_b.shape[-1]
        resid = torch.where(mask_b.unsqueeze(-1), pred[..., :d] - obs_b.nan_to_num(0.0),
                            torch.zeros_like(obs_b))
        fit = 0.5 * (resid * resid).sum((1, 2, 3)) / settings.noise**2
        return (fit + prior) / count, sol.converged & ~sol.failed, sol

    losses = torch.full((B,), float("inf"), dtype=obs.dtype)
    for _ in range(settings.steps):
        opt.zero_grad()
        loss, ok, sol = loss_of(goal, logw)
        loss.sum().backward()
        # Games whose solve failed or whose approximation was ill-posed do not move.
        for p in (goal, logw):
            assert p.grad is not None
            p.grad = torch.where(
                (ok & torch.isfinite(p.grad).flatten(1).all(1)).view(-1, 1, 1), p.grad,
                torch.zeros_like(p.grad),
            )
        opt.step()
        if sol is not None:
            warm = GameSolution(**{f: (getattr(sol, f).detach() if isinstance(
                getattr(sol, f), Tensor) else getattr(sol, f)) for f in sol.__dataclass_fields__})
    with torch.no_grad():
        loss, ok, _ = loss_of(goal, logw)
        losses = torch.where(ok & torch.isfinite(loss), loss, torch.full_like(loss, math.inf))
    per = losses.view(E, S)
    best = per.argmin(1)
    pick = torch.arange(E) * S + best
    return InverseResult(
        goals=goal.detach()[pick],
        weights=weights_of(logw.detach())[pick],
        loss=per.gather(1, best[:, None]).squeeze(1),
        start_losses=per,
        converged=ok[pick] & torch.isfinite(per.gather(1, best[:, None]).squeeze(1)),
        loss_kind=loss_kind,
        observed=k,
        seconds=time.perf_counter() - t0,
    )


def update_online(
    previous: InverseResult,
    builder: GameBuilder,
    observations: Tensor,
    dt: float,
    dynamics: str,
    prior_weights: Tensor,
    settings: InverseSettings | None = None,
    fixed: Tensor | None = None,
    steps: int | None = None,
) -> InverseResult:
    """The online mode: refit from the previous estimates when observations of a longer
    prefix arrive (one start per episode, ``steps`` Adam steps, default a third of the
    settings')."""
    settings = settings or InverseSettings()
    from dataclasses import replace

    s = replace(settings, steps=steps if steps is not None else max(1, settings.steps // 3))
    return fit_private_parameters(
        builder, observations, dt, dynamics, prior_weights, s, fixed,
        initial=(previous.goals, previous.weights),
    )
