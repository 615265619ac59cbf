"""Stochastic simulation from ECE feedback policies: the one place that samples
controls, rolls out, re-solves a receding horizon and retries unconverged games.

Boundedly rational agents sample their controls from the ECE policy,
u_t ~ N(-P_t x_t - offsets_t, Sigma_t) (Mehr et al. 2023, Thm. 1), or, as the prior
work did, from the Nash mean plus isotropic noise (:class:`Sampling`); the state may
receive process noise, x_{t+1} = f(x_t, u_t) + w_t, w_t ~ N(0, sigma_w^2 I). Two modes:

* :func:`simulate` (:func:`policy_rollout`): one full-horizon solve, closed-loop
  feedback along the horizon;
* :func:`simulate_receding` (:func:`receding_horizon`): a shorter game is re-solved at
  every step from the current state (warm started from the previous solve, shifted by
  one step) and its first control is applied, as the prior work generated its data.

Standard normal draws come from a :class:`NoiseSource`: drawn as needed from a seeded
CPU ``torch.Generator`` and moved to the device (:class:`GeneratorNoise`, so the same
seed gives the same numbers on every device), or drawn up front per episode
(:class:`DrawnNoise`, as data generation does, so that an episode's numbers do not
depend on its batch). :func:`solve_retrying` re-solves the games that did not converge
with more iterations.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from typing import Protocol

import torch
from torch import Tensor

from madg.errors import InvalidValueError, ShapeError
from madg.game.game import Game
from madg.solve.ilq import GameSolution, SolverSettings, solve_game


@dataclass(frozen=True)
class Rollout:
    """Simulated trajectories.

    Attributes:
        states: (B, T+1, n) joint states.
        controls: (B, T, M) applied joint controls.
        converged: (B,) every solve behind this trajectory converged.
        iterations: (B,) LQ solves spent on this trajectory, summed over re-solves.
        retried: (B,) some solve behind this trajectory was retried
            (:func:`solve_retrying`); None where retries were not asked for.
    """

    states: Tensor
    controls: Tensor
    converged: Tensor
    iterations: Tensor
    retried: Tensor | None = None


class NoiseSource(Protocol):
    """Standard normal draws of a batch, step by step."""

    def control(self, t: int, like: Tensor) -> Tensor:
        """Control noise (B, M) of step t, shaped like ``like`` (the mean control)."""
        ...

    def process(self, t: int, like: Tensor) -> Tensor:
        """Process noise (B, n) of step t, shaped like ``like`` (the next state)."""
        ...


@dataclass(frozen=True)
class GeneratorNoise:
    """Draws as needed from a seeded CPU generator (None: torch's global one), moved to
    the device: the same seed gives the same numbers on every device."""

    generator: torch.Generator | None = None

    def _draw(self, like: Tensor) -> Tensor:
        return torch.randn(tuple(like.shape), generator=self.generator,
                           dtype=like.dtype).to(like.device)

    def control(self, t: int, like: Tensor) -> Tensor:
        return self._draw(like)

    def process(self, t: int, like: Tensor) -> Tensor:
        return self._draw(like)


@dataclass(frozen=True)
class DrawnNoise:
    """Noise drawn up front: control (B, T, M) and process (B, T, n) or None."""

    control_noise: Tensor
    process_noise: Tensor | None = None

    def control(self, t: int, like: Tensor) -> Tensor:
        return self.control_noise[:, t]

    def process(self, t: int, like: Tensor) -> Tensor:
        if self.process_noise is None:
            raise InvalidValueError("no process noise was drawn")
        return self.process_noise[:, t]


def cholesky_factors(cov: Tensor) -> Tensor:
    """Lower Cholesky factors (..., M, M) of covariances (..., M, M), zero where a
    covariance is not positive definite (its agent then plays its mean)."""
    L, info = torch.linalg.cholesky_ex(cov)
    return torch.where((info == 0)[..., None, None], L, torch.zeros_like(L))


@dataclass(frozen=True)
class Sampling:
    """How agents sample their controls around the mean: the ECE covariances times
    ``covariance_scale``, or isotropic noise of standard deviation ``std``, or (both
    None) the mean itself."""

    covariance_scale: float | None = None
    std: float | None = None

    def __post_init__(self) -> None:
        if self.covariance_scale is not None and self.std is not None:
            raise InvalidValueError("sample from the ECE covariance or isotropically, not both")

    def factors(self, covariances: Tensor) -> Tensor | None:
        """Cholesky factors of the scaled covariances (..., M, M); None unless ECE."""
        if self.covariance_scale is None:
            return None
        scale = self.covariance_scale
        return cholesky_factors(covariances if scale == 1.0 else scale * covariances)

    def sample(self, mean: Tensor, factor: Tensor | None, draw: Callable[[], Tensor]) -> Tensor:
        """mean (B, M) + L eps (L (B, M, M) from :meth:`factors`) or + std eps, eps =
        ``draw()`` (called only when noise is added); else the mean."""
        if factor is not None:
            return mean + (factor @ draw().unsqueeze(-1)).squeeze(-1)
        if self.std is not None:
            return mean + self.std * draw()
        return mean


def _step(game: Game, x: Tensor, u: Tensor, process_noise: float, noise: NoiseSource,
          t: int) -> Tensor:
    nxt = game.step(x, u)
    if process_noise > 0:
        nxt = nxt + process_noise * noise.process(t, nxt)
    return nxt


def _nonnegative(name: str, value: float) -> None:
    """InvalidValueError unless ``value`` is a finite number >= 0."""
    if not 0 <= value < math.inf:
        raise InvalidValueError(f"{name} must be a finite number >= 0, got {value}")


def _covariance_scale(solution_temperature: float, temperature: float | None) -> float | None:
    """Factor turning the solution's covariances into those at ``temperature``; None: no noise."""
    tau = solution_temperature if temperature is None else temperature
    _nonnegative("temperature", tau)
    if tau == 0:
        return None
    if solution_temperature == 0:
        raise InvalidValueError(
            "the solution was computed at temperature 0 (no covariances); re-solve at the "
            "temperature you want to sample at"
        )
    return tau / solution_temperature


def _sampling(solution_temperature: float, temperature: float | None,
              control_noise: float | None) -> Sampling:
    """The :class:`Sampling` of :func:`simulate`'s and :func:`simulate_receding`'s
    arguments (isotropic noise of 0: the mean)."""
    if control_noise is not None:
        _nonnegative("control_noise", control_noise)
        return Sampling(std=None if control_noise == 0 else control_noise)
    return Sampling(covariance_scale=_covariance_scale(solution_temperature, temperature))


def policy_rollout(
    game: Game,
    solution: GameSolution,
    x0: Tensor,
    sampling: Sampling,
    noise: NoiseSource,
    process_noise: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """States (B, T+1, n) and controls (B, T, M) of the solution's feedback policy from
    x0 (B, n), controls sampled per ``sampling`` around the mean
    u_t = controls_t - gains_t (x_t - states_t)."""
    factors = sampling.factors(solution.covariances)
    xs, us = [x0], []
    for t in range(solution.horizon):
        x = xs[-1]
        mean = solution.mean_control(t, x)
        u = sampling.sample(mean, None if factors is None else factors[:, t],
                            partial(noise.control, t, mean))
        us.append(u)
        xs.append(_step(game, x, u, process_noise, noise, t))
    return torch.stack(xs, 1), torch.stack(us, 1)


def simulate(
    game: Game,
    solution: GameSolution,
    x0: Tensor | None = None,
    *,
    temperature: float | None = None,
    control_noise: float | None = None,
    process_noise: float = 0.0,
    generator: torch.Generator | None = None,
) -> Rollout:
    """Roll out the solution's ECE feedback policies from x0 (default: its own x0).

    Args:
        temperature: sample at this temperature (default: the solution's); 0 gives the
            deterministic Nash feedback rollout.
        control_noise: if given, isotropic control noise of this standard deviation
            replaces the ECE covariance (the prior work's data used N(0, I)).
        process_noise: standard deviation of additive state noise.
        generator: seeded CPU generator for reproducible noise.
    """
    x = solution.states[:, 0] if x0 is None else game.check_state(x0)
    if x.shape[0] != solution.batch_size:
        raise ShapeError(f"x0 has batch {x.shape[0]}, the solution {solution.batch_size}")
    if game.batch_size not in (1, solution.batch_size):
        raise ShapeError(f"the game's params have batch {game.batch_size}, the solution "
                         f"{solution.batch_size}")
    _nonnegative("process_noise", process_noise)
    sampling = _sampling(solution.temperature, temperature, control_noise)
    states, controls = policy_rollout(game, solution, x, sampling, GeneratorNoise(generator),
                                      process_noise)
    return Rollout(
        states=states,
        controls=controls,
        converged=solution.converged.clone(),
        iterations=solution.iterations.clone(),
    )


@dataclass(frozen=True)
class RetriedSolve:
    """A batch solved with retries of the games that did not converge.

    Attributes:
        solution: the solution, each retried game's from its first converged retry (its
            first solve's when none converged); ``iterations`` counts every attempt.
        retried: (B,) the game was retried.
    """

    solution: GameSolution
    retried: Tensor


WarmStart = GameSolution | Tensor | None


def _select_warm(warm: WarmStart, index: Tensor) -> WarmStart:
    if warm is None:
        return None
    return warm.select(index) if isinstance(warm, GameSolution) else warm[index]


def solve_retrying(
    game: Game,
    x0: Tensor,
    settings: SolverSettings,
    retries: int,
    warm_starts: Sequence[WarmStart] = (),
    on_solve: Callable[[], None] | None = None,
    *,
    continue_last: bool = False,
) -> RetriedSolve:
    """Solve the games, then re-solve those that did not converge up to ``retries``
    times, retry r with 2^r times the iterations and warm started by
    ``warm_starts[r % len(warm_starts)]`` (the first solve by ``warm_starts[0]``; none:
    zero controls). A converged solve does not depend on the iteration budget, so a
    retry that converges gives what a solve with the larger budget would have; a game
    no retry converges keeps its first solve. With ``continue_last`` each retry instead
    starts from the previous attempt's nominal controls and every retried game keeps
    its last attempt, converged or not. ``on_solve()`` is called after every solve (for
    progress display)."""
    if retries < 0:
        raise InvalidValueError(f"retries must be >= 0, got {retries}")
    sol = solve_game(game, x0, settings, warm_start=warm_starts[0] if warm_starts else None)
    iterations = sol.iterations
    retried = torch.zeros_like(sol.converged)
    if on_solve is not None:
        on_solve()
    for r in range(1, retries + 1):
        bad = torch.nonzero(~sol.converged).flatten()
        if bad.numel() == 0:
            break
        if continue_last:
            warm: WarmStart = sol.controls[bad]
        else:
            warm = _select_warm(warm_starts[r % len(warm_starts)], bad) if warm_starts else None
        more = replace(settings, max_iterations=settings.max_iterations * 2**r)
        sub = solve_game(game.select(bad), x0[bad], more, warm_start=warm)
        retried = retried.index_fill(0, bad, True)
        iterations = iterations.index_add(0, bad, sub.iterations)
        if continue_last:
            sol = sol.replace_games(bad, sub)
        else:
            ok = torch.nonzero(sub.converged).flatten()
            sol = sol.replace_games(bad[ok], sub.select(ok))
        if on_solve is not None:
            on_solve()
    return RetriedSolve(replace(sol, iterations=iterations), retried)


def window_game(game: Game, start: int, window: int) -> Game:
    """The sub-game of ``window`` steps starting at step ``start``: time-varying
    parameters are sliced (and held at their last value past their end)."""
    params = []
    for p in game.params:
        q = {}
        for k, v in p.items():
            if k in game.time_varying:
                idx = torch.arange(start, start + window + 1, device=v.device)
                q[k] = v.index_select(1, idx.clamp(max=v.shape[1] - 1))
            else:
                q[k] = v
        params.append(q)
    return replace(game, horizon=window, params=tuple(params))


def receding_horizon(
    game: Game,
    x0: Tensor,
    steps: int,
    window: int,
    settings: SolverSettings,
    sampling: Sampling,
    noise: NoiseSource,
    *,
    process_noise: float = 0.0,
    retries: int = 0,
    warm_start: Tensor | None = None,
    callback: Callable[[int], None] | None = None,
) -> Rollout:
    """Receding horizon from x0 (B, n): at each of ``steps`` steps the ``window``-step
    game (:func:`window_game`) is solved from the current state (the first warm started
    by ``warm_start``, the others by the previous solution shifted one step; unconverged
    games retried per :func:`solve_retrying`) and its first control, sampled per
    ``sampling``, applied. A trajectory counts as converged when all its solves did.
    ``callback(step)`` is called after every step."""
    if steps < 1 or window < 1:
        raise InvalidValueError(f"steps and window must be >= 1, got {steps}, {window}")
    b = x0.shape[0]
    xs, us = [x0], []
    converged = torch.ones(b, dtype=torch.bool, device=x0.device)
    iterations = torch.zeros(b, dtype=torch.long, device=x0.device)
    retried = torch.zeros(b, dtype=torch.bool, device=x0.device)
    warm = warm_start
    for s in range(steps):
        x = xs[-1]
        out = solve_retrying(window_game(game, s, window), x, settings, retries, (warm,))
        sol = out.solution
        converged &= sol.converged
        iterations += sol.iterations
        retried |= out.retried
        factors = sampling.factors(sol.covariances[:, 0])
        first = sol.controls[:, 0]
        u = sampling.sample(first, factors, partial(noise.control, s, first))
        us.append(u)
        xs.append(_step(game, x, u, process_noise, noise, s))
        warm = torch.cat([sol.controls[:, 1:], sol.controls[:, -1:]], dim=1)
        if callback is not None:
            callback(s)
    return Rollout(
        states=torch.stack(xs, 1),
        controls=torch.stack(us, 1),
        converged=converged,
        iterations=iterations,
        retried=retried,
    )


def simulate_receding(
    game: Game,
    x0: Tensor,
    steps: int,
    window: int,
    settings: SolverSettings | None = None,
    *,
    temperature: float | None = None,
    control_noise: float | None = None,
    process_noise: float = 0.0,
    generator: torch.Generator | None = None,
    callback: Callable[[int], None] | None = None,
) -> Rollout:
    """Receding-horizon simulation: at each of ``steps`` steps, solve the ``window``-step
    game from the current state (warm started), sample its first control, and step
    (:func:`receding_horizon`, no retries).

    ``game`` supplies agents, dt and parameters; its time-varying parameters are indexed
    from step 0 of the simulation. ``callback(step)`` is called after every step (for
    progress display).
    """
    settings = settings or SolverSettings()
    x = game.check_state(x0)
    if steps < 1 or window < 1:
        raise InvalidValueError(f"steps and window must be >= 1, got {steps}, {window}")
    _nonnegative("process_noise", process_noise)
    sampling = _sampling(settings.temperature, temperature, control_noise)
    roll = receding_horizon(game, x, steps, window, settings, sampling,
                            GeneratorNoise(generator), process_noise=process_noise,
                            callback=callback)
    return replace(roll, retried=None)
