"""Inverse games with known features: fit each agent's private goal and weights per episode
from the first k + 1 observed steps.

Per episode the unknowns are theta_i = (g_i, log w_i) of every agent (weights positive
through the log; fixed weights of the scenario, such as the crossing's control effort,
stay fixed and fix the cost's scale against the temperature). Two losses:

* ``likelihood`` (full states observed, no step missing): the negative equilibrium
  log-likelihood of the demonstrated controls (recovered by inverting the dynamics) under
  the ECE of the game's LQ approximation around the observed prefix
  (:func:`madg.solve.likelihood.equilibrium_log_likelihood`) of the full-horizon game;
  for a prefix (k < T) the trajectory is completed by the current estimates' equilibrium
  mean path from x_k (a fixed nominal, refreshed every few steps) and only steps < k are
  scored (a truncated k-step game would misread the plan: the goal distance's gradient
  has unit length, so a short horizon cannot tell how far the goal is);
* ``path`` (positions only, missing steps, or any k): the squared distance between the
  observed coordinates and the equilibrium mean path of the full game from the observed
  initial state, divided by the noise variance (Li et al., AAMAS 2023), with gradients
  of the equilibrium by implicit differentiation (:mod:`madg.solve.implicit`).

Both add a prior: the empirical Gaussian of the training episodes' parameters (goals in the
agents' initial frames and log-weights, :mod:`madg.inverse.prior`), whose mean and sigma
points are also the starts; without one, a weak Gaussian on log w around the prior mean
and goals guessed ahead of the last observed position. Batched over episodes and over the
starts; batched per-game BFGS (:mod:`madg.inverse.optim`) or Adam; the start with the
lowest loss wins. :func:`update_online` continues a fit from its estimates when a new step
arrives.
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
from madg.inverse.optim import bfgs_iteration, bfgs_reevaluate, bfgs_start
from madg.inverse.prior import ParameterPrior, from_frame, initial_frames, to_frame
from madg.solve.ilq import GameSolution, SolverSettings, solve_game
from madg.solve.implicit import AdjointSettings, solve_game_differentiable
from madg.solve.likelihood import demonstration_controls, equilibrium_log_likelihood
from madg.solve.simulate import window_game

#: builds the batch of B games from weights (B, N, K) and goals (B, N, 2).
GameBuilder = Callable[[Tensor, Tensor], Game]

LOSSES = ("auto", "likelihood", "path")
OPTIMIZERS = ("bfgs", "adam")


@dataclass(frozen=True)
class InverseSettings:
    """Settings of :func:`fit_private_parameters`."""

    loss: str = "auto"
    """"likelihood", "path" or "auto" (the likelihood when full states are observed with
    no step missing, so the controls are recoverable; else the path distance)."""
    optimizer: str = "bfgs"
    """"bfgs" (batched per-game BFGS, one loss and gradient evaluation per iteration,
    :mod:`madg.inverse.optim`) or "adam"."""
    starts: int = 1
    """Starts per episode: with an empirical prior its mean and sigma points
    (:meth:`madg.inverse.prior.ParameterPrior.sigma_points`); without one, goal guesses at
    ``start_distances`` ahead of the last observed position."""
    start_distances: tuple[float, ...] = (0.5, 2.0, 4.0, 6.0)
    """Without a prior: distances (m) of the goal guesses along the observed heading from
    the last observed position (the first ``starts`` are used; cycled if fewer)."""
    steps: int = 32
    """Iterations (BFGS) or steps (Adam) per fit."""
    learning_rate: float = 0.05
    """Adam step size (on goals in metres and log-weights)."""
    max_step: float = 1.0
    """BFGS: the longest step per game (Euclidean, in metres and log-weights)."""
    noise: float = 0.05
    """Observation noise standard deviation (m) of the path loss."""
    prior_scale: float = 1.0
    """Without an empirical prior: standard deviation of the Gaussian prior on each
    log-weight around the prior mean (goals have no prior then)."""
    empirical_prior: bool = True
    """Fit with the empirical prior of the training episodes' parameters where the data
    hold them (:func:`madg.inverse.known.empirical_prior`); False: the weak log-weight
    prior only."""
    prior_floor: float = 0.02
    """Floor added to the empirical prior's standard deviations (see
    :func:`madg.inverse.prior.fit_prior`)."""
    frame_min_speed: float = 1e-3
    """Slowest speed (m/s) whose direction defines an agent's initial frame (the first
    observed velocity at least this fast, see :func:`madg.inverse.prior.initial_frames`)."""
    temperature: float = 0.2
    """ECE temperature of the likelihood (the data's)."""
    whiten: bool = True
    """BFGS with a prior: optimise the whitened coordinates xi, z = mu + L xi (L L' = the
    prior's covariance), rather than goals and log-weights as they are."""
    refresh: int = 4
    """Iterations between refreshes of the likelihood's completion of a prefix (k < T) by
    the current estimates' equilibrium mean path from x_k."""
    adjoint_iterations: int = 3
    """Adjoint iterations of the path loss's implicit gradient (a few suffice for descent;
    the exact gradient needs more, see :class:`madg.solve.implicit.AdjointSettings`)."""
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(tolerance=1e-6, max_iterations=50)
    )
    """Solver settings of the equilibrium solves of the path loss."""

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise InvalidValueError(f"unknown loss {self.loss!r}; choose {', '.join(LOSSES)}")
        if self.optimizer not in OPTIMIZERS:
            raise InvalidValueError(f"unknown optimizer {self.optimizer!r}; choose "
                                    f"{', '.join(OPTIMIZERS)}")
        if self.starts < 1 or self.steps < 0 or not self.learning_rate > 0:
            raise InvalidValueError("starts must be >= 1, steps >= 0, learning_rate > 0")
        if not self.noise > 0 or not self.prior_scale > 0 or not self.temperature > 0:
            raise InvalidValueError("noise, prior_scale and temperature must be > 0")
        if not self.max_step > 0 or self.prior_floor < 0 or self.refresh < 1:
            raise InvalidValueError("max_step must be > 0, prior_floor >= 0, refresh >= 1")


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


def _detach_solution(sol: GameSolution) -> GameSolution:
    return GameSolution(**{f: (getattr(sol, f).detach() if isinstance(
        getattr(sol, f), Tensor) else getattr(sol, f)) for f in sol.__dataclass_fields__})


def fit_private_parameters(
    builder: GameBuilder,
    observations: Tensor,
    dt: float,
    dynamics: str,
    prior_weights: Tensor,
    settings: InverseSettings | None = None,
    fixed: Tensor | None = None,
    initial: tuple[Tensor, Tensor] | None = None,
    prior: ParameterPrior | None = None,
) -> InverseResult:
    """Fit goals and weights of every agent of E episodes from observations of steps 0..k.

    The objective per episode is the negative log-posterior divided by the number of
    observed agent-steps: (-log p(data | theta) - log p(theta)) / (k N) for the
    likelihood, (squared residuals / (2 noise^2) - log p(theta)) / (observed entries) for
    the path loss; p(theta) is ``prior`` (goals in the agents' initial frames and
    log-weights) or, without one, the weak log-weight prior of ``settings.prior_scale``.

    Args:
        builder: ``builder(weights (B, N, K), goals (B, N, 2)) -> Game`` (horizon T, the
            scenario's known features); B = E times the number of starts.
        observations: (E, k+1, N, d) observed states (d = n) or positions (d = 2);
            NaN marks a missing value (steps 0 and 1 must be observed).
        dt: time step; dynamics: the agents' dynamics name (for the initial state).
        prior_weights: (N, K) or (E, N, K) the weights' start without an empirical
            prior, and the value of the fixed ones.
        settings: fit settings.
        fixed: (K,) bool, weights that are not fitted (kept at ``prior_weights``).
        initial: (goals (E, N, 2), weights (E, N, K)) to start from instead of the
            guesses (one start per episode: the online mode).
        prior: the empirical prior (:mod:`madg.inverse.prior`), or None.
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
        full = kind == "states" and bool(observed.all())
        loss_kind = "likelihood" if full else "path"
    if loss_kind == "likelihood" and (kind != "states" or not bool(observed.all())):
        raise InvalidValueError(
            "the likelihood needs full states at every observed step (controls are "
            "recovered from consecutive states); use the path loss"
        )
    K = prior_weights.shape[-1]
    if prior is not None and prior.num_weights != K:
        raise ShapeError(f"the prior has {prior.num_weights} weights, the game {K}")
    w0 = prior_weights.to(obs).expand(E, N, K)
    free_b = torch.ones(K, dtype=torch.bool) if fixed is None else ~fixed.bool()
    free = free_b.to(obs)
    origin, axis = initial_frames(obs, observed, dynamics, settings.frame_min_speed)
    if initial is not None:
        S = 1
        goals0 = initial[0].to(obs).unsqueeze(1)
        logw0 = initial[1].to(obs).clamp(min=1e-8).log().unsqueeze(1)
    elif prior is not None:
        S = settings.starts
        pts = prior.sigma_points(S).to(obs)  # (S, 2 + K)
        goals0 = from_frame(pts[:, :2].view(1, S, 1, 2), origin.unsqueeze(1),
                            axis.unsqueeze(1))
        logw0 = torch.where(free_b, pts[:, 2:].view(1, S, 1, K), w0.log().unsqueeze(1))
        logw0 = logw0.expand(E, S, N, K)
    else:
        S = settings.starts
        dists = [settings.start_distances[s % len(settings.start_distances)]
                 for s in range(S)]
        goals0 = _goal_guesses(obs, observed, dists)  # (E, S, N, 2)
        logw0 = w0.log().unsqueeze(1).expand(E, S, N, K)
    B = E * S
    goal = goals0.reshape(B, N, 2).clone()
    logw = logw0.reshape(B, N, K).clone()
    mean_log = w0.log().repeat_interleave(S, 0)
    obs_b = obs.repeat_interleave(S, 0)
    mask_b = observed.repeat_interleave(S, 0)
    origin_b, axis_b = origin.repeat_interleave(S, 0), axis.repeat_interleave(S, 0)
    x0 = initial_state(obs_b, dt, dynamics)
    count = mask_b.sum((1, 2)).clamp(min=1).to(obs)
    cont: list[GameSolution | None] = [None]
    warm: list[GameSolution | None] = [None]

    def weights_of(lw: Tensor) -> Tensor:
        return torch.where(free_b, lw.exp(), mean_log.exp())

    def prior_term(goal: Tensor, lw: Tensor) -> Tensor:
        if prior is None:
            return _prior(lw, mean_log, settings.prior_scale, free)
        return prior.neg_log_density(to_frame(goal, origin_b, axis_b), lw, free_b)

    def refresh(goal: Tensor, lw: Tensor) -> None:
        """The completion of the prefix (k < T) by the estimates' mean path from x_k: a
        fixed nominal of the likelihood's expansion (a truncated k-step game would misread
        the plan: the goal distance's gradient has unit length)."""
        if loss_kind != "likelihood" or k >= T:
            return
        with torch.no_grad():
            game = builder(weights_of(lw.detach()), goal.detach())
            rest = window_game(game, k, T - k)
            xk = obs_b[:, k].reshape(B, -1)
            cont[0] = solve_game(rest, xk, settings.solver, warm_start=cont[0])

    def loss_of(goal: Tensor, lw: Tensor) -> tuple[Tensor, Tensor]:
        game = builder(weights_of(lw), goal)
        prior_nlp = prior_term(goal, lw)
        if loss_kind == "likelihood":
            states = obs_b.reshape(B, k1, -1)
            controls = None
            if k < T:
                cs = cont[0]
                assert cs is not None
                prefix_u = demonstration_controls(window_game(game, 0, k), states)
                controls = torch.cat([prefix_u, cs.controls], 1)
                states = torch.cat([states, cs.states[:, 1:]], 1)
            lik = equilibrium_log_likelihood(
                game, states, controls, temperature=settings.temperature,
                settings=settings.solver,
            )
            nll = -lik.log_prob[:, :k].sum((1, 2))
            return (nll + prior_nlp) / (k * N), lik.ok
        sol = solve_game_differentiable(
            game, x0, settings.solver, warm_start=warm[0],
            adjoint=AdjointSettings(iterations=settings.adjoint_iterations, policies=False),
        )
        warm[0] = _detach_solution(sol)
        pred = sol.states[:, :k1].reshape(B, k1, N, n)
        d = obs_b.shape[-1]
        resid = torch.where(mask_b.unsqueeze(-1), pred[..., :d] - obs_b.nan_to_num(0.0),
                            torch.zeros_like(obs_b))
        fit = 0.5 * (resid * resid).sum((1, 2, 3)) / settings.noise**2
        return (fit + prior_nlp) / count, sol.converged & ~sol.failed


    # The optimiser's coordinates: with a prior, the whitened xi (z = mu + L xi per agent,
    # L L' = Sigma over the goal and the free weights), so that the prior's Hessian is
    # I / (kN) and H_0 = kN I is its exact inverse (the tight and the loose directions of
    # the prior, e.g. the goal's lateral offset and its distance, no longer differ by
    # orders of magnitude in curvature); else goals and log-weights as they are.
    if prior is not None and settings.whiten:
        D = 2 + K
        keep = torch.cat([torch.ones(2, dtype=torch.bool), free_b])
        idx = torch.nonzero(keep).flatten()
        chol = torch.zeros(D, D, dtype=obs.dtype)
        sub = prior.covariance.to(obs)[idx][:, idx]
        chol[idx.unsqueeze(1), idx.unsqueeze(0)] = torch.linalg.cholesky(sub)
        solvable = chol + torch.diag((~keep).to(obs))
        mu = prior.mean.to(obs)
        mask = keep.repeat(N)

        def split(x: Tensor) -> tuple[Tensor, Tensor]:
            z = mu + x.reshape(B, N, D) @ chol.T
            return (from_frame(z[..., :2], origin_b, axis_b),
                    torch.where(free_b, z[..., 2:], mean_log))

        def join(goal: Tensor, lw: Tensor) -> Tensor:
            z = torch.cat([to_frame(goal, origin_b, axis_b), lw], -1) - mu
            xi = torch.linalg.solve_triangular(solvable, z.reshape(-1, D, 1), upper=False)
            return (xi.reshape(B, N, D) * keep).flatten(1)

        h0: float | None = None
    else:
        mask = torch.cat([torch.ones(2 * N, dtype=torch.bool), free_b.repeat(N)])

        def split(x: Tensor) -> tuple[Tensor, Tensor]:
            return x[:, : 2 * N].reshape(B, N, 2), x[:, 2 * N :].reshape(B, N, K)

        def join(goal: Tensor, lw: Tensor) -> Tensor:
            return torch.cat([goal.flatten(1), lw.flatten(1)], 1)

        h0 = None

    def objective(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = x.detach().requires_grad_(True)
        loss, ok = loss_of(*split(x))
        (grad,) = torch.autograd.grad(loss.sum(), x)
        # a non-finite loss or gradient (degenerate observations: agents on top of each
        # other) is a failed evaluation: no step is taken from it or toward it
        ok = ok & torch.isfinite(loss) & torch.isfinite(grad).all(1)
        return loss.detach(), grad, ok

    refresh(goal, logw)
    if settings.optimizer == "bfgs":
        state = bfgs_start(objective, join(goal, logw), mask, h0=h0)
        for it in range(1, settings.steps + 1):
            state = bfgs_iteration(objective, state, settings.max_step)
            if it % settings.refresh == 0 and it < settings.steps and k < T:
                refresh(*split(state.x))
                state = bfgs_reevaluate(objective, state)
        goal, logw = (t.detach() for t in split(state.x))
    else:
        goal.requires_grad_(True)
        logw.requires_grad_(True)
        opt = torch.optim.Adam([goal, logw], lr=settings.learning_rate)
        for it in range(settings.steps):
            if it and it % settings.refresh == 0:
                refresh(goal, logw)
            opt.zero_grad()
            loss, ok = loss_of(goal, logw)
            loss.sum().backward()
            # Games whose solve failed or whose approximation was ill-posed do not move.
            for p in (goal, logw):
                assert p.grad is not None
                p.grad = torch.where(
                    (ok & torch.isfinite(p.grad).flatten(1).all(1)).view(-1, 1, 1), p.grad,
                    torch.zeros_like(p.grad),
                )
            opt.step()
        goal, logw = goal.detach(), logw.detach()
    refresh(goal, logw)  # a fresh completion at the final estimates
    with torch.no_grad():
        loss, ok = loss_of(goal, logw)
        losses = torch.where(ok & torch.isfinite(loss), loss, torch.full_like(loss, math.inf))
    per = losses.view(E, S)
    best = per.argmin(1)
    pick = torch.arange(E) * S + best
    best_loss = per.gather(1, best[:, None]).squeeze(1)
    return InverseResult(
        goals=goal[pick],
        weights=weights_of(logw)[pick],
        loss=best_loss,
        start_losses=per,
        converged=ok[pick] & torch.isfinite(best_loss),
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
    prior: ParameterPrior | None = None,
) -> InverseResult:
    """The online mode: refit from the previous estimates when observations of a longer
    prefix arrive (one start per episode, ``steps`` iterations, default a third of the
    settings'), with the same ``prior``."""
    settings = settings or InverseSettings()
    from dataclasses import replace

    s = replace(settings, steps=steps if steps is not None else max(1, settings.steps // 3))
    return fit_private_parameters(
        builder, observations, dt, dynamics, prior_weights, s, fixed,
        initial=(previous.goals, previous.weights), prior=prior,
    )
