"""How much do an agent's private weights and goal show in its trajectory?

On a generated ``crossing`` data set, solves every episode's game (mean, temperature 0)
with its true goals and weights, then with one of them taken from another episode
(seeded permutation), and prints the mean change of the agents' positions over steps
1-10 (what the online fit of a new agent sees at k = 10) and 11-60: whole weight
vectors, goals, and each weight alone. Games that do not converge are left out.
Usage::

    .venv/bin/python benchmarks/weight_identifiability.py DATA.h5 [--seed 0]
"""

from __future__ import annotations

import argparse
import json

import torch

from madg.data import io
from madg.game.library import navigation_game
from madg.solve.ilq import SolverSettings, solve_game


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="a crossing data set (madg generate --scenario crossing)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = io.load(args.data)
    if data.scenario != "crossing":
        raise SystemExit(f"{args.data}: a crossing data set is needed, got {data.scenario!r}")
    E, N, T = data.num_episodes, data.num_agents, data.horizon
    effort = float(data.settings.get("scenario", {}).get("control_effort", 0.4))
    goal, w = data.params["goal"], data.params["weights"]
    x0 = data.states[:, 0].reshape(E, -1)
    perm = torch.randperm(E, generator=torch.Generator().manual_seed(args.seed))

    def paths(g: torch.Tensor, ww: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        game = navigation_game(g, ww, horizon=T, dt=data.dt, control_effort=effort)
        sol = solve_game(game, x0, SolverSettings(temperature=0.0))
        return sol.states.reshape(E, T + 1, N, -1)[..., :2], sol.converged

    ref, ok0 = paths(goal, w)
    cases = {"weights": (goal, w[perm]), "goal": (goal[perm], w)}
    for k, name in enumerate(data.weight_names):
        ww = w.clone()
        ww[..., k] = w[perm][..., k]
        cases[f"weight {name}"] = (goal, ww)
    out = {}
    for name, (g, ww) in cases.items():
        p, ok = paths(g, ww)
        d = (p - ref).norm(dim=-1)[ok0 & ok]
        out[name] = {"steps_1_10_m": round(float(d[:, 1:11].mean()), 4),
                     "steps_11_end_m": round(float(d[:, 11:].mean()), 4),
                     "episodes": int((ok0 & ok).sum())}
        print(f"{name:>28}: mean position change {out[name]['steps_1_10_m']:.3f} m over steps "
              f"1-10, {out[name]['steps_11_end_m']:.3f} m over 11-{T}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
