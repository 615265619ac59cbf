"""Quality statistics of a data set: collisions, goals, minimum distances, interaction.

Positions are the first two entries of each agent's state (true of the double
integrator, the unicycle and imported position data). With r the agent radius (the
scenario's ``radius``, 0.25 m when unknown):

* **collision rate**: share of episodes whose minimum distance between any two agents,
  over all steps, is below the combined radius 2r;
* **goal-reach rate**: share of episodes in which every agent ends within
  ``goal_tolerance`` of its goal (only with a ``goal`` parameter);
* **minimum distance**: quantiles and a histogram of the per-episode minimum distance;
* **interaction rate**: share of episodes whose agents would collide without avoidance.
  With goals: moving on straight lines from their starts to their goals at a common
  pace, p_i(s) = p_i(0) + s (g_i - p_i(0)), s in [0, 1], two agents come closer than 2r
  (any common time-warp s(t) gives the same minimum, so this holds for rest-to-rest
  motion too). Without goals, for known dynamics: their zero-control rollouts from the
  initial states (going on as they started, the prior work's reference) come closer
  than 2r; otherwise the straight lines from starts to final positions are used.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from madg.data.dataset import SPLIT_NAMES, Dataset
from madg.errors import DataError
from madg.game.dynamics import DYNAMICS

DEFAULT_RADIUS = 0.25
GOAL_TOLERANCE = 0.5
"""Distance to its goal (m) within which an agent counts as having reached it."""
HISTOGRAM_EDGES = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0, float("inf"))
"""Bin edges (m) of the minimum-distance histogram."""




def zero_control_rollout(ds: Dataset) -> Tensor:
    """(E, T+1, N, n) rollouts of each episode's initial state with zero controls under
    the data set's dynamics (the prior work's reference: going on as one started)."""
    if ds.dynamics not in DYNAMICS:
        raise DataError(f"no dynamics model for {ds.dynamics!r} (known: "
                        f"{', '.join(sorted(DYNAMICS))})")
    dyn = DYNAMICS[ds.dynamics](ds.dt)
    x = ds.states[:, 0]
    u = x.new_zeros(*x.shape[:-1], dyn.control_dim)
    out = [x]
    for _ in range(ds.horizon):
        out.append(dyn(out[-1], u))
    return torch.stack(out, dim=1)


def dataset_radius(ds: Dataset) -> float:
    """The agent radius recorded in the data set's settings (else 0.25 m)."""
    st = ds.settings
    for where in (st.get("scenario"), st):
        if isinstance(where, dict) and "radius" in where:
            return float(where["radius"])
    return DEFAULT_RADIUS


def pairwise_min_distance(positions: Tensor) -> Tensor:
    """Minimum over time and agent pairs of ||p_i - p_j|| for positions (E, T, N, 2) ->
    (E,); +inf with fewer than two agents."""
    E, _, N, _ = positions.shape
    if N < 2:
        return positions.new_full((E,), float("inf"))
    d = (positions.unsqueeze(-2) - positions.unsqueeze(-3)).norm(dim=-1)  # (E, T, N, N)
    eye = torch.eye(N, dtype=torch.bool, device=positions.device)
    d = d.masked_fill(eye, float("inf"))
    return d.flatten(1).amin(1)


def straight_line_min_distance(start: Tensor, end: Tensor, points: int = 201) -> Tensor:
    """Minimum pairwise distance (E,) of agents moving at a common pace on straight lines
    from start (E, N, 2) to end (E, N, 2)."""
    s = torch.linspace(0.0, 1.0, points, dtype=start.dtype, device=start.device)
    path = start.unsqueeze(1) + s[None, :, None, None] * (end - start).unsqueeze(1)
    return pairwise_min_distance(path)


def _quantiles(x: Tensor) -> dict[str, float]:
    q = torch.tensor([0.05, 0.25, 0.5, 0.75, 0.95], dtype=x.dtype)
    v = torch.quantile(x, q).tolist()
    return {
        "min": float(x.min()), "p05": v[0], "p25": v[1], "median": v[2], "p75": v[3],
        "p95": v[4], "max": float(x.max()), "mean": float(x.mean()),
    }


def quality_stats(ds: Dataset, radius: float | None = None,
                  goal_tolerance: float = GOAL_TOLERANCE) -> dict[str, Any]:
    """The statistics of the module docstring (JSON-serialisable), with episode counts
    per split. ``radius`` defaults to :func:`dataset_radius`."""
    r = dataset_radius(ds) if radius is None else float(radius)
    pos = ds.states[..., :2].to(torch.float64)
    out: dict[str, Any] = {
        "episodes": ds.num_episodes,
        "splits": {k: int((ds.split == v).sum()) for k, v in SPLIT_NAMES.items()},
        "radius": r,
        "goal_tolerance": goal_tolerance,
    }
    if ds.num_agents >= 2:
        dmin = pairwise_min_distance(pos)
        out["collision_rate"] = float((dmin < 2 * r).double().mean())
        out["min_distance"] = _quantiles(dmin)
        edges = torch.tensor(HISTOGRAM_EDGES, dtype=torch.float64)
        counts = torch.bucketize(dmin, edges[1:-1], right=True).bincount(minlength=len(edges) - 1)
        out["min_distance_histogram"] = {
            "edges": [e if e != float("inf") else "inf" for e in HISTOGRAM_EDGES],
            "counts": counts.tolist(),
        }
        goal = ds.params.get("goal")
        if goal is not None and goal.shape[-1] == 2:
            free = straight_line_min_distance(pos[:, 0], goal.to(torch.float64))
            out["interaction_reference"] = "straight paths to the goals"
        elif ds.dynamics in DYNAMICS:
            free = pairwise_min_distance(zero_control_rollout(ds)[..., :2].to(torch.float64))
            out["interaction_reference"] = "zero-control rollouts"
        else:
            free = straight_line_min_distance(pos[:, 0], pos[:, -1])
            out["interaction_reference"] = "straight paths to the final positions"
        interacting = free < 2 * r
        out["interaction_rate"] = float(interacting.double().mean())
        if bool(interacting.any()):
            coll = (dmin < 2 * r)[interacting]
            out["collision_rate_interacting"] = float(coll.double().mean())
    else:
        out.update(collision_rate=None, min_distance=None, interaction_rate=None)
    goal = ds.params.get("goal")
    if goal is not None and goal.shape[-1] == 2:
        err = (pos[:, -1] - goal.to(torch.float64)).norm(dim=-1)  # (E, N)
        out["goal_reach_rate"] = float((err < goal_tolerance).all(-1).double().mean())
        out["goal_error"] = _quantiles(err.flatten())
    else:
        out["goal_reach_rate"] = None
    return out


def format_stats(stats: dict[str, Any]) -> list[str]:
    """Human-readable lines of the statistics (for ``madg info`` and summaries)."""

    def pct(x: Any) -> str:
        return "n/a" if x is None else f"{100 * float(x):.1f}%"

    lines = []
    lines.append(f"collision rate (min distance < {2 * stats.get('radius', DEFAULT_RADIUS):g} m): "
                 f"{pct(stats.get('collision_rate'))}")
    if "collision_rate_interacting" in stats:
        lines.append(f"  of interacting episodes: {pct(stats['collision_rate_interacting'])}")
    tol = stats.get("goal_tolerance", GOAL_TOLERANCE)
    lines.append(f"goal-reach rate (all agents within {tol:g} m): "
                 f"{pct(stats.get('goal_reach_rate'))}")
    lines.append(f"interaction rate ({stats.get('interaction_reference', 'paths')} without "
                 f"avoidance would collide): {pct(stats.get('interaction_rate'))}")
    md = stats.get("min_distance")
    if md:
        lines.append("minimum distance (m): " + ", ".join(
            f"{k} {md[k]:.3f}" for k in ("min", "p05", "p25", "median", "p75", "p95", "max")))
        h = stats.get("min_distance_histogram")
        if h:
            e = h["edges"]
            lines.append("  histogram: " + ", ".join(
                f"[{e[i]}, {e[i + 1]}): {c}" for i, c in enumerate(h["counts"])))
    ge = stats.get("goal_error")
    if ge:
        lines.append(f"final goal error (m): median {ge['median']:.3f}, p95 {ge['p95']:.3f}, "
                     f"max {ge['max']:.3f}")
    g = stats.get("generation")
    if g:
        lines.append(f"generation: {g['generated']} of {g['requested']} episodes kept, "
                     f"{g['dropped']} dropped (solver did not converge), {g['retried']} retried, "
                     f"{g['solver_iterations'] / max(g['requested'], 1):.1f} LQ solves per episode")
    return lines
