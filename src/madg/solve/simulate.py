"""Stochastic simulation from ECE feedback policies.

Boundedly rational agents sample their controls from the ECE policy,
u_t ~ N(-P_t x_t - offsets_t, Sigma_t) (Mehr et al. 2023, Thm. 1), and the state may
receive process noise, x_{t+1} = f(x_t, u_t) + w_t, w_t ~ N(0, sigma_w^2 I). Two modes:

* :func:`simulate`: one full-horizon solve, closed-loop feedback along the horizon;
* :func:`simulate_receding`: a shorter game is re-solved at every step from the current
  state (warm started from the previous solve, shifted by one step) and its first
  control is applied, as the prior work generated its data.

Noise is drawn on the CPU from a seeded ``torch.Generator`` and moved to the device, so
the same seed gives the same numbers on every device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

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
    """

    states: Tensor
    controls: Tensor
    converged: Tensor
    iterations: Tensor


def _noise(shape: tuple[int, ...], generator: torch.Generator | None, like: Tensor) -> Tensor:
    return torch.randn(shape, generator=generator, dtype=like.dtype).to(like.device)


def _sample(
    mean: Tensor,
    cov: Tensor | None,
    control_noise: float | None,
    generator: torch.Generator | None,
) -> Tensor:
    """mean (B, M) plus N(0, cov) (cov (B, M, M)) or isotropic N(0, control_noise^2 I)."""
    if control_noise is not None:
        if control_noise == 0:
            return mean
        return mean + control_noise * _noise(tuple(mean.shape), generator, mean)
    if cov is None:
        return mean
    eps = _noise(tuple(mean.shape), generator, mean)
    L, info = torch.linalg.cholesky_ex(cov)
    L = torch.where((info == 0)[:, None, None], L, torch.zeros_like(L))
    return mean + (L @ eps.unsqueeze(-1)).squeeze(-1)


def _covariance_scale(solution_temperature: float, temperature: float | None) -> float | None:
    """Factor turning the solution's covariances into those at ``temperature``; None: no noise."""
    tau = solution_temperature if temperature is None else temperature
    if tau < 0:
        raise InvalidValueError(f"temperature must be >= 0, got {tau}")
    if tau == 0:
        return None
    if solution_temperature == 0:
        raise InvalidValueError(
            "the solution was computed at temperature 0 (no covariances); re-solve at the "
            "temperature you want to sample at"
        )
    return tau / solution_temperature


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
    scale = (
        None if control_noise is not None else _covariance_scale(solution.temperature, temperature)
    )
    xs, us = [x], []
    for t in range(solution.horizon):
        mean = solution.mean_control(t, xs[-1])
        cov = None if scale is None else scale * solution.covariances[:, t]
        u = _sample(mean, cov, control_noise, generator)
        nxt = game.step(xs[-1], u)
        if process_noise > 0:
            nxt = nxt + process_noise * _noise(tuple(nxt.shape), generator, nxt)
        us.append(u)
        xs.append(nxt)
    return Rollout(
        states=torch.stack(xs, 1),
        controls=torch.stack(us, 1),
        converged=solution.converged.clone(),
        iterations=solution.iterations.clone(),
    )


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
    game from the current state (warm started), sample its first control, and step.

    ``game`` supplies agents, dt and parameters; its time-varying parameters are indexed
    from step 0 of the simulation. ``callback(step)`` is called after every step (for
    progress display).
    """
    settings = settings or SolverSettings()
    x = game.check_state(x0)
    if steps < 1 or window < 1:
        raise InvalidValueError(f"steps and window must be >= 1, got {steps}, {window}")
    scale = (
        None if control_noise is not None else _covariance_scale(settings.temperature, temperature)
    )
    b = x.shape[0]
    xs, us = [x], []
    converged = torch.ones(b, dtype=torch.bool, device=x.device)
    iterations = torch.zeros(b, dtype=torch.long, device=x.device)
    warm: Tensor | None = None
    for s in range(steps):
        sub = window_game(game, s, window)
        sol = solve_game(sub, xs[-1], settings, warm_start=warm)
        converged &= sol.converged
        iterations += sol.iterations
        cov = None if scale is None else scale * sol.covariances[:, 0]
        u = _sample(sol.controls[:, 0], cov, control_noise, generator)
        nxt = game.step(xs[-1], u)
        if process_noise > 0:
            nxt = nxt + process_noise * _noise(tuple(nxt.shape), generator, nxt)
        us.append(u)
        xs.append(nxt)
        warm = torch.cat([sol.controls[:, 1:], sol.controls[:, -1:]], dim=1)
        if callback is not None:
            callback(s)
    return Rollout(
        states=torch.stack(xs, 1),
        controls=torch.stack(us, 1),
        converged=converged,
        iterations=iterations,
    )
