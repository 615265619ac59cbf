"""The scenarios' configurations: their parameters, ranges and defaults, and the check
of a configuration (:func:`check_config`). The builders and the registry are in
:mod:`madg.data.scenarios`."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from madg.errors import MadgError
from madg.game.library import MAXENT_MADG_X0

Range = tuple[float, float]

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
    """Number of agents, 2 to 8 (three or more: :mod:`madg.data.crossing_many`)."""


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


def _number(v: Any, integer: bool) -> bool:
    if isinstance(v, bool):
        return False
    if integer:
        return isinstance(v, int) or (isinstance(v, float) and v.is_integer())
    return isinstance(v, int | float)


def coerce_option(scenario: str, name: str, v: Any, default: Any) -> Any:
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
        if not 2 <= cfg.num_agents <= 8:
            raise MadgError(f"crossing: num_agents must be 2 to 8, got {cfg.num_agents}")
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
