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
from typing import Any

import torch
from torch import Tensor

from madg.errors import MadgError
from madg.game.game import Game
from madg.game.library import (
    MAXENT_MADG_FEATURES,
    MAXENT_MADG_WEIGHTS,
    MAXENT_MADG_X0,
    PAPER_FEATURES,
    maxent_madg_game,
    navigation_game,
)

Range = tuple[float, float]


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


# ---- configurations --------------------------------------------------------------


@dataclass(frozen=True)
class NavigationCosts:
    """The navigation scenarios' shared settings: the paper's costs with private weights
    drawn per agent, ``w_goal sqrt(||p - g||^2 + 1e-3) + w_inv sum_j 1 / (||p_i - p_j||
    + 1e-6) + w_acc sqrt(||a||^2 + 1e-6) + control_effort ||a||^2``, and the episode
    length."""

    horizon: int = 60
    """Steps per episode."""
    dt: float = 0.1
    """Time step (s)."""
    goal_weight: Range = (0.75, 1.5)
    """Range of the private weight of the goal distance."""
    inverse_distance_weight: Range = (1.0, 3.0)
    """Range of the private weight of the inverse distance (summed over the others)."""
    acceleration_weight: Range = (0.02, 0.1)
    """Range of the private weight of the acceleration norm."""
    control_effort: float = 0.4
    """Fixed weight of the quadratic control effort ||a||^2 (all agents; it keeps the
    ECE covariance bounded and the solver's Newton steps well posed)."""
    radius: float = 0.25
    """Agent radius (m), for the statistics: a collision is a distance below 2 radius."""
    warm_start_duration: float = 4.0
    """Duration (s) of the warm start's rest-to-rest motion to the goal."""
    detour: float = 0.6
    """Lateral amplitude (m) of the warm start's avoiding detour (solver initial guess)."""


@dataclass(frozen=True)
class CrossingConfig(NavigationCosts):
    """Two double-integrator agents whose paths cross (the ``crossing`` scenario).

    Geometry: a crossing point c uniform in [-crossing_region, crossing_region]^2;
    agent 0 heads in a uniform direction e_0, agent 1 in e_1 at ``crossing_angle`` from
    it (either side); each path has a length L_i in ``path_length`` and reaches c at the
    fraction f_i = 1/2 +- ``timing_jitter`` of its length, start s_i = c - f_i L_i e_i
    and goal g_i = c + (1 - f_i) L_i e_i. Moving at a common pace both agents would
    reach c at nearly the same time, so most episodes need avoidance.
    Costs per agent: ``w_goal sqrt(||p - g||^2 + 1e-3) + w_inv / (||p_i - p_j|| + 1e-6)
    + w_acc sqrt(||a||^2 + 1e-6) + control_effort ||a||^2`` (:class:`NavigationCosts`).
    """

    path_length: Range = (6.0, 8.0)
    """Range of each agent's straight start-goal distance (m)."""
    crossing_angle: Range = (60.0, 120.0)
    """Range of the angle between the two paths (degrees)."""
    crossing_region: float = 0.5
    """Half-width of the square the crossing point is drawn from (m)."""
    timing_jitter: float = 0.1
    """Each agent reaches the crossing point at 1/2 +- this fraction of its path."""
    initial_speed: Range = (0.0, 0.5)
    """Range of the initial speed along the path (m/s); 0 starts at rest."""
    num_agents: int = 2
    """Number of agents (the crossing has exactly two)."""


@dataclass(frozen=True)
class CircleConfig(NavigationCosts):
    """N double integrators on a circle, each heading for the opposite point.

    Agent k starts at angle phi_0 + 2 pi k / N (+- ``angle_jitter``) on a circle of
    radius R in ``circle_radius`` and its goal is the opposite point (+- ``goal_jitter``
    per coordinate); costs and weight ranges as in :class:`CrossingConfig`, the inverse
    distance summed over all other agents.
    """

    num_agents: int = 4
    """Number of agents (2 to 16)."""
    circle_radius: Range = (3.0, 4.0)
    """Range of the circle's radius (m)."""
    angle_jitter: float = 0.1
    """Each start angle is moved by up to this (rad)."""
    goal_jitter: float = 0.25
    """Each goal coordinate is moved by up to this (m)."""
    detour: float = 0.8
    """Lateral amplitude (m) of the warm start's swerve (all to the right, a roundabout)."""


@dataclass(frozen=True)
class MaxEntConfig:
    """The prior work's unicycle crossing (notes Sec. 3).

    Agent i tracks the zero-control rollout of its initial state (a straight line at
    constant speed): ``c_i = w1 ||s_i - ref_i(t)||^2 + w2 ||u_i||^2 + w3 (0.2 d + 1)^-10``,
    d = ||p_i - p_j|| - 2 radius, with the prior work's weights ([1, 1, 8 | 0.5, 0.5, 10]
    for two agents). By default every episode starts from the prior work's fixed initial
    state (agent 1 east from (-4, 0), agent 2 north from (0, -4), 1.33 m/s); with
    ``random_initial`` each position, speed and heading is perturbed uniformly.
    """

    num_agents: int = 2
    """Number of agents: 2 or 3 (the prior work's two variants)."""
    horizon: int = 60
    """Simulated steps."""
    dt: float = 0.1
    """Time step (s)."""
    radius: float = 0.25
    """Agent radius r in the collision cost (m)."""
    random_initial: bool = False
    """Perturb the fixed initial state per episode (otherwise all episodes share it)."""
    position_jitter: float = 0.5
    """With random_initial: each start coordinate moves by up to this (m)."""
    speed_jitter: float = 0.2
    """With random_initial: each initial speed changes by up to this (m/s)."""
    heading_jitter: float = 0.2
    """With random_initial: each initial heading turns by up to this (rad)."""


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
    """

    name: str
    config_type: type
    build: Callable[..., Episodes]
    draws: Callable[[Any], int]
    dynamics: str
    weight_names: Callable[[Any], tuple[str, ...]]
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
            _coerce(self.name, k, v, getattr(cfg, k))
        kw = {k: _coerce(self.name, k, v, getattr(cfg, k)) for k, v in merged.items()}
        cfg = replace(cfg, **kw)
        check_config(self.name, cfg)
        return cfg

    def weights_from_uniform(self, cfg: Any, u: Tensor) -> Tensor:
        """Weights (..., K) of identities from uniforms (..., 3) (population scenarios)."""
        return _paper_weights(u, cfg)


def _number(v: Any, integer: bool) -> bool:
    if isinstance(v, bool):
        return False
    if integer:
        return isinstance(v, int) or (isinstance(v, float) and v.is_integer())
    return isinstance(v, int | float)


def _coerce(scenario: str, name: str, v: Any, default: Any) -> Any:
    """``v`` as the type of the parameter's default; a value of another type (null, a
    string for a number, 2.5 for an integer) raises MadgError instead of being cast."""
    if isinstance(default, tuple):
        if (not isinstance(v, list | tuple) or len(v) != len(default)
                or not all(_number(x, False) for x in v)):
            raise MadgError(f"{scenario}: {name} must be a range [low, high] of two numbers, "
                            f"got {v!r}")
        return tuple(float(x) for x in v)
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise MadgError(f"{scenario}: {name} must be true or false, got {v!r}")
        return v
    if isinstance(default, int):
        if not _number(v, True):
            raise MadgError(f"{scenario}: {name} must be an integer, got {v!r}")
        return int(v)
    if isinstance(default, float):
        if not _number(v, False):
            raise MadgError(f"{scenario}: {name} must be a number, got {v!r}")
        return float(v)
    return v


def check_config(name: str, cfg: Any) -> None:
    """Raise MadgError naming the first impossible parameter of a configuration."""
    # The horizon first: its message is the one bound (>= 1) for every value below it.
    if cfg.horizon < 1:
        raise MadgError(f"{name}: horizon must be >= 1, got {cfg.horizon}")
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        values = v if isinstance(v, tuple) else (v,)
        if any(isinstance(x, float) and not math.isfinite(x) for x in values):
            raise MadgError(f"{name}: {f.name} must be finite, got {v}")
        if isinstance(v, tuple):
            if len(v) != 2 or not v[0] <= v[1]:
                raise MadgError(f"{name}: {f.name} must be a range (low, high) with low <= "
                                f"high, got {v}")
            if f.name != "crossing_angle" and v[0] < 0:
                raise MadgError(f"{name}: {f.name} must be >= 0, got {v}")
        elif isinstance(v, bool):
            continue
        elif isinstance(v, int | float) and v < 0:
            raise MadgError(f"{name}: {f.name} must be >= 0, got {v}")
    if not cfg.dt > 0:
        raise MadgError(f"{name}: dt must be > 0, got {cfg.dt}")
    if isinstance(cfg, CrossingConfig):
        if cfg.num_agents != 2:
            raise MadgError(f"crossing: the crossing has 2 agents, got {cfg.num_agents}; "
                            "use the circle scenario for more")
        if not (cfg.crossing_angle[0] > 0 and cfg.crossing_angle[1] < 180):
            raise MadgError(f"crossing: crossing_angle must lie in (0, 180) degrees, got "
                            f"{cfg.crossing_angle}")
        if cfg.timing_jitter >= 0.5:
            raise MadgError(f"crossing: timing_jitter must be < 0.5, got {cfg.timing_jitter}")
        if cfg.path_length[0] <= 0:
            raise MadgError(f"crossing: path_length must be > 0, got {cfg.path_length}")
    if isinstance(cfg, CircleConfig):
        if not 2 <= cfg.num_agents <= 16:
            raise MadgError(f"circle: num_agents must be 2 to 16, got {cfg.num_agents}")
        if cfg.circle_radius[0] <= 0:
            raise MadgError(f"circle: circle_radius must be > 0, got {cfg.circle_radius}")
    if isinstance(cfg, MaxEntConfig) and cfg.num_agents not in MAXENT_MADG_X0:
        raise MadgError(
            f"maxent-madg: num_agents must be one of {sorted(MAXENT_MADG_X0)} (the prior "
            f"work's variants), got {cfg.num_agents}"
        )


SCENARIOS: dict[str, Scenario] = {
    "crossing": Scenario(
        name="crossing",
        config_type=CrossingConfig,
        build=lambda cfg, u, weights=None, window=10: crossing(cfg, u, weights),
        draws=lambda cfg: 17,
        dynamics="double_integrator",
        weight_names=lambda cfg: PAPER_FEATURES,
    ),
    "circle": Scenario(
        name="circle",
        config_type=CircleConfig,
        build=lambda cfg, u, weights=None, window=10: circle(cfg, u, weights),
        draws=lambda cfg: 2 + 6 * cfg.num_agents,
        dynamics="double_integrator",
        weight_names=lambda cfg: PAPER_FEATURES,
    ),
    "maxent-madg": Scenario(
        name="maxent-madg",
        config_type=MaxEntConfig,
        build=maxent_madg,
        draws=lambda cfg: 4 * cfg.num_agents,
        dynamics="unicycle",
        weight_names=lambda cfg: MAXENT_MADG_FEATURES,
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
