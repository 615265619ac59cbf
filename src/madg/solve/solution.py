"""What the iterative solver takes and returns: :class:`SolverSettings` and
:class:`GameSolution` (with the per-agent costs of a trajectory, :func:`total_costs`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from madg.errors import InvalidValueError, NonFiniteError
from madg.game.game import Game
from madg.solve.expand import flat_params


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :func:`solve_game`."""

    max_iterations: int = 50
    """Most iterations per game (the expansion at the initial nominal counts as one)."""
    tolerance: float = 1e-3
    """Converged when the equilibrium residual max_t ||y_t||_inf (the largest gradient of any
    agent's Q-function in its own control, cost units per control unit) falls below this."""
    temperature: float = 1.0
    """ECE temperature tau: covariance tau (S^ii)^-1; 0 gives the deterministic Nash game."""
    max_forced_steps: int = 40
    """Times per game a step is taken without progress when no step size makes any (a
    non-monotone escape, e.g. from a symmetric stand-off); then the game is stalled."""
    max_step_halvings: int = 8
    """Shorter steps 2^-1 .. 2^-K tried (in one batched call) when a full step makes no
    progress; a game with none that does is stalled."""
    max_extrapolation: float = 8.0
    """Longest extrapolated step tried in a steady linear regime (after
    ``extrapolate_after`` iterations, two full steps in a row that shrank the residual by
    nearly the same ratio r in [``extrapolate_rate``, 0.99]): the step 1/(1-r), at most
    this, is tried first and a full step if it makes no progress. The convexified
    iteration converges linearly (the PSD projection of the collision Hessians drops
    curvature), so many agents need it; 1 turns it off."""
    extrapolate_after: int | None = None
    """Iterations before a game may take extrapolated steps (``max_extrapolation``);
    None: 15 for games of one or two agents (nearly all converge in fewer and keep the
    plain iteration and its numbers), 6 for three or more (they converge linearly at
    r ~ 0.6 to 0.85 from about the fifth iteration: 3 and 4 agents take 17 to 20 % fewer
    iterations; BENCHMARKS.md)."""
    extrapolate_rate: float | None = None
    """Smallest steady ratio r that extrapolates; None: 0.7 for one or two agents, 0.4
    for three or more."""
    watchdog_after: int | None = None
    """Iterations in a row that worsened the residual (forced steps) after which a game's
    forced steps take the longest step within twice the residual instead of the least
    worsening one (the shortest, 2^-K, which creeps); 0: off; None: 3 where ``merit``
    "auto" chose "l2", else 0. It converges most of the 8-agent circle's stalled games,
    but it also changes some two-agent crossing games' path (within the tolerance)."""
    control_regularization: float = 1e-6
    """Added to the diagonal of each agent's own-control cost Hessian."""
    state_regularization: float = 0.0
    """Smallest shift mu of each agent's state Hessian; per game, mu grows tenfold (from
    1e-3) while an agent's own-control problem is ill-posed and relaxes tenfold after
    every accepted step (Levenberg-Marquardt)."""
    convexify: bool = True
    """Project cost Hessians onto the PSD cone (exact gradients kept): per feature for the
    built-in feature costs, by an eigenvalue clip for any other cost. Without it the
    iteration can be drawn to saddle points (agents passing through each other)."""
    max_regularization_increases: int = 10
    """Tenfold increases of the shift before a game counts as failed."""
    divergence_threshold: float = 1e6
    """A rollout with any |state| above this counts as diverged."""
    merit: str = "auto"
    """What a step must lower to be accepted: ``"max"``, the equilibrium residual
    max_t ||y_t||_inf itself, or ``"l2"``, sqrt(sum_t ||y_t||^2) of the same gradients
    (smoother: the LQ step of a nearly symmetric many-agent game lowers it where the max
    stalls); ``"auto"``: "max" for games of one or two agents (their solutions as they
    always were), "l2" with watchdog steps for three or more (the 8-agent circle: 99 %
    converged against 86 %, in half the time; BENCHMARKS.md). Convergence is
    max_t ||y_t||_inf < tolerance either way."""

    def for_agents(self, agents: int) -> SolverSettings:
        """These settings with ``merit="auto"`` and the None of ``watchdog_after``,
        ``extrapolate_after`` and ``extrapolate_rate`` resolved for games of ``agents``
        agents."""
        many = agents >= 3
        auto_l2 = self.merit == "auto" and many
        merit = "l2" if auto_l2 else ("max" if self.merit == "auto" else self.merit)
        watchdog = self.watchdog_after
        if watchdog is None:
            watchdog = 3 if auto_l2 else 0
        after = self.extrapolate_after
        if after is None:
            after = 6 if many else 15
        rate = self.extrapolate_rate
        if rate is None:
            rate = 0.4 if many else 0.7
        return replace(self, merit=merit, watchdog_after=watchdog, extrapolate_after=after,
                       extrapolate_rate=rate)

    def __post_init__(self) -> None:
        if not self.max_extrapolation >= 1.0:
            raise InvalidValueError(f"max_extrapolation must be >= 1, got {self.max_extrapolation}")
        if self.extrapolate_rate is not None and not 0.0 < self.extrapolate_rate < 0.99:
            raise InvalidValueError(
                f"extrapolate_rate must be in (0, 0.99), got {self.extrapolate_rate}")
        for name in ("tolerance", "temperature", "control_regularization",
                     "state_regularization", "divergence_threshold"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise NonFiniteError(f"SolverSettings.{name} must be finite, got {value}")
        for name in ("max_forced_steps", "max_step_halvings", "max_regularization_increases",
                     "watchdog_after", "extrapolate_after"):
            if (getattr(self, name) or 0) < 0:
                raise InvalidValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.divergence_threshold > 0:
            raise InvalidValueError(
                f"divergence_threshold must be > 0, got {self.divergence_threshold}"
            )
        if self.max_iterations < 1:
            raise InvalidValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not self.tolerance > 0:
            raise InvalidValueError(f"tolerance must be > 0, got {self.tolerance}")
        if self.temperature < 0:
            raise InvalidValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.control_regularization <= 0:
            raise InvalidValueError("control_regularization must be > 0")
        if self.state_regularization < 0:
            raise InvalidValueError("state_regularization must be >= 0")
        if self.merit not in ("auto", "max", "l2"):
            raise InvalidValueError(f"merit must be 'auto', 'max' or 'l2', got {self.merit!r}")


@dataclass(frozen=True)
class GameSolution:
    """ECE of a batch of games: agent controls u_t ~ N(-P_t x_t - offsets_t, Sigma_t).

    Attributes:
        states: (B, T+1, n) nominal (mean) joint states.
        controls: (B, T, M) nominal joint controls.
        gains: (B, T, M, n) feedback gains P_t.
        offsets: (B, T, M) offsets in absolute coordinates: u_t = -P_t x_t - offsets_t
            reproduces the nominal, offsets_t = -(controls_t + P_t states_t).
        covariances: (B, T, M, M) block-diagonal ECE covariances (per-agent blocks).
        value_matrices: (B, N, n, n) value Hessians Z^i_0 of the first step (deviation
            coordinates; :func:`madg.solve.solve_lq_game` gives every step's).
        value_vectors: (B, N, n) value gradients zeta^i_0 of the first step.
        costs: (B, N) each agent's total cost along the nominal trajectory.
        converged: (B,) equilibrium residual below the tolerance.
        iterations: (B,) iterations used, at most ``max_iterations`` (the expansion at the
            initial nominal counts as the first; an iteration's line search may try
            several step sizes).
        residual: (B,) final equilibrium residual max_t ||y_t||_inf (see the module doc).
        failed: (B,) the initial nominal could not be expanded (non-finite rollout or
            ill-posed LQ game); such a game's states may be non-finite, its gains and
            offsets are zero. Later failures only reject steps (the result is the last
            good iterate).
        temperature: the ECE temperature the covariances were computed with.
    """

    states: Tensor
    controls: Tensor
    gains: Tensor
    offsets: Tensor
    covariances: Tensor
    value_matrices: Tensor
    value_vectors: Tensor
    costs: Tensor
    converged: Tensor
    iterations: Tensor
    residual: Tensor
    failed: Tensor
    temperature: float

    @property
    def batch_size(self) -> int:
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.controls.shape[1])

    def mean_control(self, t: int, x: Tensor) -> Tensor:
        """Mean control (B, M) of the feedback policy at step t in joint state x (B, n)."""
        return self.controls[:, t] - (
            self.gains[:, t] @ (x - self.states[:, t]).unsqueeze(-1)
        ).squeeze(-1)

    def replace_games(self, index: Tensor, other: GameSolution) -> GameSolution:
        """A new solution: this one with games ``index`` (K,) replaced by the K games of
        ``other`` (same horizon, sizes and temperature; this one is left as it is)."""
        if other.temperature != self.temperature:
            raise InvalidValueError(
                f"cannot merge solutions at temperatures {self.temperature} and "
                f"{other.temperature}"
            )
        kw: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                w = getattr(other, f.name)
                kw[f.name] = v.index_put((index.to(v.device),), w.to(v.device))
            else:
                kw[f.name] = v
        return GameSolution(**kw)

    def select(self, index: Tensor) -> GameSolution:
        """The sub-batch ``index`` of the solution."""
        kw: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.index_select(0, index.to(v.device)) if isinstance(v, Tensor) else v
        return GameSolution(**kw)


def total_costs(game: Game, x: Tensor, u: Tensor) -> Tensor:
    """Each agent's total cost (B, N) along x (B, T+1, n), u (B, T, M)."""
    b, T1, n = x.shape
    T = T1 - 1
    M = u.shape[-1]
    t_run = torch.arange(T, device=x.device, dtype=x.dtype).repeat(b)
    t_end = torch.full((b,), float(T), device=x.device, dtype=x.dtype)
    xf, uf = x[:, :T].reshape(b * T, n), u.reshape(b * T, M)
    out = []
    for i, agent in enumerate(game.agents):
        run = agent.cost(xf, uf, t_run, flat_params(game, i, b, T)).reshape(b, T).sum(1)
        end = agent.cost(x[:, T], None, t_end, flat_params(game, i, b, 1, offset=T))
        out.append(run + end)
    return torch.stack(out, dim=-1)
