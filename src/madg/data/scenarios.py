"""Scenarios: the games a data set is generated from.

A scenario turns per-episode random numbers into a batch of games: the agents, their
initial states, their private parameters (goal and cost weights, drawn per episode from
documented ranges, or fixed per identity of a finite population) and candidate warm
starts for the solver. Randomness enters only as uniforms ``u`` (B, draws) that the
generator draws per episode from that episode's own seeded stream
(:mod:`madg.data.generate`), so an episode does not depend on the batch it is made in.

Scenarios (``SCENARIOS``):

* ``crossing`` (default): two planar double integrators with the paper's costs
  (Sec. IV-B: goal distance, inverse distance, acceleration norm, plus a small fixed
  quadratic control effort) whose straight start-goal paths cross near the origin at
  about the same time, so that they must avoid each other (:class:`CrossingConfig`).
* ``maxent-madg``: the prior work's data set (Mehr et al. 2023; notes Sec. 3): unicycles
  tracking straight constant-speed references with control and collision costs, the
  prior work's weights and fixed initial state, isotropic N(0, I) control noise and a
  10-step receding horizon over 60 steps; optionally random initial states
  (:class:`MaxEntConfig`).
* ``circle``: N double integrators on a circle, each heading for the opposite point,
  with the paper's costs (:class:`CircleConfig`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from madg.data.crossing_many import crossing_draws, crossing_many
from madg.data.scenario_configs import (
    CircleConfig,
    CrossingConfig,
    MaxEntConfig,
    NavigationCosts,
    Range,
    check_config,
    coerce_option,
)
from madg.errors import DataError, MadgError
from madg.game.game import Game
from madg.game.library import (
    MAXENT_MADG_FEATURES,
    MAXENT_MADG_WEIGHTS,
    MAXENT_MADG_X0,
    PAPER_FEATURES,
    maxent_madg_game,
    navigation_game,
)

if TYPE_CHECKING:
    from madg.data.dataset import Dataset
    from madg.data.spec import GenerationSpec

__all__ = [
    "SCENARIOS",
    "CircleConfig",
    "CrossingConfig",
    "Episodes",
    "MaxEntConfig",
    "NavigationCosts",
    "Range",
    "Scenario",
    "check_config",
    "circle",
    "crossing",
    "data_game",
    "detour_paths",
    "get_scenario",
    "maxent_madg",
    "maxent_reference",
    "path_controls",
]


@dataclass(frozen=True)
class Episodes:
    """The games of a batch of B episodes, ready to solve.

    Attributes:
        game: the batched game (private parameters (B, ...)); for receding-horizon
            scenarios its horizon is the re-solved window.
        x0: (B, n) initial joint states.
        params: private parameters to store with the data, name -> (B, N, k).
        warm_starts: candidate nominal controls (B, T, M) for the solver: the first is
            used, the next ones on retries of games that did not converge. Empty: zero
            controls.
    """

    game: Game
    x0: Tensor
    params: dict[str, Tensor]
    warm_starts: tuple[Tensor, ...] = ()


# ---- helpers -------------------------------------------------------------------------


def _span(u: Tensor, r: Range) -> Tensor:
    """Map uniforms in [0, 1) to the range r."""
    return r[0] + (r[1] - r[0]) * u


def _unit(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def _rot(e: Tensor, angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * e[..., 0] - s * e[..., 1], s * e[..., 0] + c * e[..., 1]], -1)


def path_controls(path: Tensor, v0: Tensor, dt: float) -> Tensor:
    """Double-integrator controls (B, T, N*2) that follow the positions ``path``
    (B, T+2, N, 2) from initial velocities v0 (B, N, 2): v_t = (p_{t+1} - p_t) / dt
    for t >= 1 and u_t = (v_{t+1} - v_t) / dt with v_0 the true initial velocity. The
    rollout reproduces path[1:T+1] exactly when path[1] = path[0] + v0 dt, and up to the
    constant offset path[0] + v0 dt - path[1] otherwise."""
    v = (path[:, 1:] - path[:, :-1]) / dt  # (B, T+1, N, 2)
    v = torch.cat([v0.unsqueeze(1), v[:, 1:]], dim=1)
    u = (v[:, 1:] - v[:, :-1]) / dt  # (B, T, N, 2)
    return u.reshape(u.shape[0], u.shape[1], -1)


def detour_paths(
    start: Tensor, goal: Tensor, side: Tensor, amplitude: float, T: int, steps: int | None = None
) -> Tensor:
    """Rest-to-rest paths (B, T+2, N, 2) from start (steps 0 and 1) to goal (from step
    ``steps``, default T, on), start and goal (B, N, 2), with the smooth minimum-effort
    profile sigma = 3 tau^2 - 2 tau^3, bent sideways by ``amplitude sin^2(pi sigma)``
    along the unit vectors ``side`` (B, N, 2)."""
    k = torch.arange(T + 2, dtype=start.dtype, device=start.device)
    tau = ((k - 1) / max((T if steps is None else steps) - 1, 1)).clamp(0.0, 1.0)
    sig = (3 * tau**2 - 2 * tau**3)[None, :, None, None]
    bump = amplitude * torch.sin(math.pi * sig) ** 2
    return start[:, None] + sig * (goal - start)[:, None] + bump * side[:, None]


def _navigation(
    cfg: NavigationCosts, start: Tensor, goal: Tensor, v0: Tensor,
    weights: Tensor, sides: list[Tensor],
) -> Episodes:
    B, N, _ = start.shape
    T, dt = cfg.horizon, cfg.dt
    game = navigation_game(goal, weights, horizon=T, dt=dt, control_effort=cfg.control_effort)
    x0 = torch.cat([start, v0], dim=-1).reshape(B, 4 * N)
    steps = max(2, round(cfg.warm_start_duration / dt))
    warm = tuple(
        path_controls(detour_paths(start, goal, s, cfg.detour, T, steps), v0, dt) for s in sides
    )
    return Episodes(game=game, x0=x0, params={"goal": goal, "weights": weights}, warm_starts=warm)


def _paper_weights(u: Tensor, cfg: NavigationCosts) -> Tensor:
    """(..., 3) uniforms -> the paper's three weights."""
    return torch.stack(
        [
            _span(u[..., 0], cfg.goal_weight),
            _span(u[..., 1], cfg.inverse_distance_weight),
            _span(u[..., 2], cfg.acceleration_weight),
        ],
        dim=-1,
    )


# ---- crossing --------------------------------------------------------------------------


def crossing(cfg: CrossingConfig, u: Tensor, weights: Tensor | None = None) -> Episodes:
    """The ``crossing`` scenario for B episodes from uniforms u (B, 17) (see
    :class:`CrossingConfig`); ``weights`` (B, 2, 3) replaces the drawn weights (agent
    identities of a population).

    Warm starts: both agents on their straight paths, bent by ``detour`` so that the
    agent that would reach the crossing first passes in front (bending away from the
    other's approach) and the other behind; the retry candidate swaps the roles.
    """
    B = u.shape[0]
    c = _span(u[:, 0:2], (-cfg.crossing_region, cfg.crossing_region))
    th0 = 2 * math.pi * u[:, 2]
    sign = torch.where(u[:, 3] < 0.5, -1.0, 1.0).to(u)
    th1 = th0 + sign * torch.deg2rad(_span(u[:, 4], cfg.crossing_angle))
    e = torch.stack([torch.stack([torch.cos(t), torch.sin(t)], -1) for t in (th0, th1)], 1)
    length = _span(u[:, 5:7], cfg.path_length).unsqueeze(-1)  # (B, 2, 1)
    frac = _span(u[:, 7:9], (0.5 - cfg.timing_jitter, 0.5 + cfg.timing_jitter)).unsqueeze(-1)
    start = c[:, None] - frac * length * e
    goal = c[:, None] + (1 - frac) * length * e
    v0 = _span(u[:, 9:11], cfg.initial_speed).unsqueeze(-1) * e
    w = _paper_weights(u[:, 11:17].reshape(B, 2, 3), cfg) if weights is None else weights

    def sides(first0: Tensor) -> Tensor:
        # The first agent bends towards where the other is going, the second towards
        # where the first came from: both widen the gap at the crossing.
        def perp(a: Tensor, b: Tensor) -> Tensor:
            return _unit(b - (a * b).sum(-1, keepdim=True) * a)

        f = first0[:, None]
        n0 = torch.where(f, perp(e[:, 0], e[:, 1]), perp(e[:, 0], -e[:, 1]))
        n1 = torch.where(f, perp(e[:, 1], -e[:, 0]), perp(e[:, 1], e[:, 0]))
        return torch.stack([n0, n1], 1)

    first0 = frac[:, 0, 0] <= frac[:, 1, 0]
    return _navigation(cfg, start, goal, v0, w, [sides(first0), sides(~first0)])


# ---- circle ----------------------------------------------------------------------------


def circle(cfg: CircleConfig, u: Tensor, weights: Tensor | None = None) -> Episodes:
    """The ``circle`` scenario for B episodes from uniforms u (B, 2 + 6N) (see
    :class:`CircleConfig`). Warm starts: every agent swerves to its right by ``detour``
    (a roundabout); the retry candidate swerves left."""
    B, N = u.shape[0], cfg.num_agents
    phi0 = 2 * math.pi * u[:, 0:1]
    R = _span(u[:, 1:2], cfg.circle_radius).unsqueeze(-1)  # (B, 1, 1)
    k = torch.arange(N, dtype=u.dtype, device=u.device)
    phi = phi0 + 2 * math.pi * k / N + _span(u[:, 2 : 2 + N], (-cfg.angle_jitter, cfg.angle_jitter))
    dirs = torch.stack([torch.cos(phi), torch.sin(phi)], -1)  # (B, N, 2)
    start = R * dirs
    jitter = _span(u[:, 2 + N : 2 + 3 * N].reshape(B, N, 2), (-cfg.goal_jitter, cfg.goal_jitter))
    goal = -start + jitter
    v0 = torch.zeros_like(start)
    w = weights
    if w is None:
        w = _paper_weights(u[:, 2 + 3 * N : 2 + 6 * N].reshape(B, N, 3), cfg)
    heading = _unit(goal - start)
    right = _rot(heading, torch.full_like(heading[..., 0], -math.pi / 2))
    return _navigation(cfg, start, goal, v0, w, [right, -right])


# ---- maxent-madg ------------------------------------------------------------------------


def maxent_reference(x0: Tensor, steps: int, dt: float) -> Tensor:
    """Zero-control unicycle rollouts (B, steps + 1, 4N) of x0 (B, 4N): straight lines at
    constant speed, the prior work's reference."""
    B = x0.shape[0]
    s = x0.reshape(B, -1, 4)
    k = torch.arange(steps + 1, dtype=x0.dtype, device=x0.device)[None, :, None]
    v, th = s[:, None, :, 2], s[:, None, :, 3]
    px = s[:, None, :, 0] + v * torch.cos(th) * dt * k
    py = s[:, None, :, 1] + v * torch.sin(th) * dt * k
    ref = torch.stack([px, py, v.expand_as(px), th.expand_as(px)], dim=-1)
    return ref.reshape(B, steps + 1, -1)


def maxent_madg(
    cfg: MaxEntConfig, u: Tensor, weights: Tensor | None = None, window: int = 10
) -> Episodes:
    """The ``maxent-madg`` scenario for B episodes from uniforms u (B, 4N) (used only
    with ``random_initial``); the game's horizon is ``window`` (the receding window, or
    the whole episode for a full-horizon solve) and its reference covers the whole
    simulation plus one window."""
    B, N = u.shape[0], cfg.num_agents
    base = torch.tensor(MAXENT_MADG_X0[N], dtype=u.dtype, device=u.device).expand(B, 4 * N)
    x0 = base.clone()
    if cfg.random_initial:
        d = 2 * u.reshape(B, N, 4) - 1  # uniform in [-1, 1)
        scale = torch.tensor(
            [cfg.position_jitter, cfg.position_jitter, cfg.speed_jitter, cfg.heading_jitter],
            dtype=u.dtype, device=u.device,
        )
        x0 = (base.reshape(B, N, 4) + d * scale).reshape(B, 4 * N)
    if weights is None:
        weights = torch.tensor(MAXENT_MADG_WEIGHTS[N], dtype=u.dtype, device=u.device)
        weights = weights.expand(B, N, 3).clone()
    ref = maxent_reference(x0, cfg.horizon + window, cfg.dt)
    game = maxent_madg_game(x0, weights, horizon=window, dt=cfg.dt, radius=cfg.radius,
                            reference=ref)
    return Episodes(game=game, x0=x0, params={"weights": weights})


# ---- registry --------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A named scenario: its configuration type, its builder and its generation defaults.

    Attributes:
        name: the name on the command line.
        config_type: the frozen configuration dataclass (parameters and ranges).
        build: ``build(config, u, weights, window) -> Episodes``; ``window`` is the
            horizon of the game to solve (scenarios without time-varying parameters
            build the whole episode's game and ignore it).
        draws: number of uniforms per episode, ``draws(config)``.
        dynamics: the agents' dynamics name stored with the data.
        weight_names: names of the private weights.
        mode: default generation mode, "full" (one full-horizon solve, closed-loop
            feedback) or "receding" (a window re-solved every step).
        temperature: default ECE temperature.
        sampling: default control sampling, "ece" (the ECE covariance at the
            temperature) or "isotropic" (N(0, control_noise^2 I) around the mean).
        control_noise: default standard deviation of isotropic control noise.
        population: whether agent identities with fixed weights are supported.
        game: ``game(scenario, spec, data, episodes, horizon, weights, goals) -> Game``,
            the game of episodes of a data set it generated (see :meth:`game_for`).
    """

    name: str
    config_type: type
    build: Callable[..., Episodes]
    draws: Callable[[Any], int]
    dynamics: str
    weight_names: Callable[[Any], tuple[str, ...]]
    game: Callable[..., Game]
    mode: str = "full"
    temperature: float = 0.2
    sampling: str = "ece"
    control_noise: float = 1.0
    population: bool = True

    def configure(self, options: Mapping[str, Any] | None = None, **overrides: Any) -> Any:
        """The scenario's configuration with ``options`` and ``overrides`` (None values
        are ignored) applied; unknown names and impossible values raise MadgError."""
        merged = {**dict(options or {}), **{k: v for k, v in overrides.items() if v is not None}}
        known = {f.name: f for f in fields(self.config_type)}
        unknown = sorted(set(merged) - set(known))
        if unknown:
            raise MadgError(
                f"scenario {self.name!r} has no parameter {unknown[0]!r}; it has "
                f"{', '.join(sorted(known))}"
            )
        cfg = self.config_type()
        # Every given value is checked, also an option that an override replaces.
        for k, v in dict(options or {}).items():
            coerce_option(self.name, k, v, getattr(cfg, k))
        kw = {k: coerce_option(self.name, k, v, getattr(cfg, k)) for k, v in merged.items()}
        cfg = replace(cfg, **kw)
        check_config(self.name, cfg)
        return cfg

    def weights_from_uniform(self, cfg: Any, u: Tensor) -> Tensor:
        """Weights (..., K) of identities from uniforms (..., 3) (population scenarios)."""
        return _paper_weights(u, cfg)

    def game_for(
        self,
        data: Dataset,
        episodes: Tensor | None = None,
        horizon: int | None = None,
        weights: Tensor | None = None,
        goals: Tensor | None = None,
    ) -> Game:
        """The game that generated ``episodes`` (default all) of ``data`` (made by this
        scenario, as its generation spec says), batch E, horizon ``horizon`` (default
        the episode length T), with time-varying parameters indexed from the episode's
        step 0 and long enough for any window within the episode.

        ``weights`` (E, N, K) and ``goals`` (E, N, 2) replace the data's true
        parameters. Raises DataError where the data's game is not known."""
        from madg.data.spec import generation_spec

        spec = generation_spec(data)
        if spec is None or spec.scenario != self.name:
            raise DataError(f"no game is known for scenario {data.scenario!r} from the "
                            f"{self.name!r} scenario")
        index = torch.arange(data.num_episodes) if episodes is None else episodes
        T = data.horizon if horizon is None else horizon
        w = data.params.get("weights") if weights is None else weights
        if w is None:
            raise DataError(f"the {data.scenario!r} data set has no weights: its game is unknown")
        if weights is None:
            w = w[index]
        return self.game(self, spec, data, index, T, w, goals)


def data_game(
    data: Dataset,
    episodes: Tensor | None = None,
    horizon: int | None = None,
    weights: Tensor | None = None,
    goals: Tensor | None = None,
) -> Game:
    """The game of a data set, from the scenario that generated it
    (:meth:`Scenario.game_for`); DataError for data of no known scenario."""
    if data.scenario not in SCENARIOS:
        raise DataError(
            f"no game is known for scenario {data.scenario!r}; the games of "
            f"{', '.join(sorted(SCENARIOS))} data sets are"
        )
    return SCENARIOS[data.scenario].game_for(data, episodes, horizon, weights, goals)


def _navigation_game(scenario: Scenario, spec: GenerationSpec, data: Dataset, index: Tensor,
                     T: int, w: Tensor, goals: Tensor | None) -> Game:
    """The navigation scenarios' game (the paper's costs, the fixed control effort)."""
    if goals is None and "goal" in data.params:
        goals = data.params["goal"][index]
    if goals is None:
        raise DataError(f"no game is known for {scenario.name!r} data without per-agent "
                        "'goal' parameters")
    w, goals = w.to(data.states), goals.to(data.states)
    if int(w.shape[-1]) == 4:  # a per-agent control-effort weight stored with the others
        game = navigation_game(goals, w[..., :3], horizon=T, dt=data.dt,
                               dynamics=scenario.dynamics, control_effort=1.0)
        return game.with_params([{**p, "weights": w[:, i]} for i, p in enumerate(game.params)])
    return navigation_game(goals, w, horizon=T, dt=data.dt, dynamics=scenario.dynamics,
                           control_effort=spec.control_effort)


def _maxent_game(scenario: Scenario, spec: GenerationSpec, data: Dataset, index: Tensor,
                 T: int, w: Tensor, goals: Tensor | None) -> Game:
    """The prior work's game: references from each episode's initial state, covering
    the episode plus one re-planning window."""
    x0 = data.states[index, 0].reshape(index.numel(), -1)
    ref = maxent_reference(x0, data.horizon + (spec.window or 0), data.dt)
    return maxent_madg_game(x0, w.to(x0), horizon=T, dt=data.dt, radius=spec.radius,
                            reference=ref)


SCENARIOS: dict[str, Scenario] = {
    "crossing": Scenario(
        name="crossing",
        config_type=CrossingConfig,
        build=lambda cfg, u, weights=None, window=10: (
            crossing(cfg, u, weights) if cfg.num_agents == 2 else crossing_many(cfg, u, weights)),
        draws=lambda cfg: 17 if cfg.num_agents == 2 else crossing_draws(cfg.num_agents),
        dynamics="double_integrator",
        weight_names=lambda cfg: PAPER_FEATURES,
        game=_navigation_game,
    ),
    "circle": Scenario(
        name="circle",
        config_type=CircleConfig,
        build=lambda cfg, u, weights=None, window=10: circle(cfg, u, weights),
        draws=lambda cfg: 2 + 6 * cfg.num_agents,
        dynamics="double_integrator",
        weight_names=lambda cfg: PAPER_FEATURES,
        game=_navigation_game,
    ),
    "maxent-madg": Scenario(
        name="maxent-madg",
        config_type=MaxEntConfig,
        build=maxent_madg,
        draws=lambda cfg: 4 * cfg.num_agents,
        dynamics="unicycle",
        weight_names=lambda cfg: MAXENT_MADG_FEATURES,
        game=_maxent_game,
        mode="receding",
        temperature=1.0,
        sampling="isotropic",
        control_noise=1.0,
        population=False,
    ),
}


def get_scenario(name: str) -> Scenario:
    """The scenario ``name``; an unknown name raises MadgError listing the known ones."""
    if name not in SCENARIOS:
        raise MadgError(f"unknown scenario {name!r}; choose from {', '.join(sorted(SCENARIOS))}")
    return SCENARIOS[name]
