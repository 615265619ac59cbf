"""How much do an agent's private weights and goal show in its trajectory?

On a generated ``crossing`` data set, solves every episode's game (mean, temperature 0)
with its true goals and weights, then with one of them taken from another episode
(seeded permutation), and prints the mean change of the agents' positions over steps
1-10 (what the online fit of a new agent sees at k = 10) and 11-60: whole weight
vectors, goals, and each weight alone. Games that do not converge are left out.
Usage::

    .venv/bin/python benchmarks/weight_identifiability.py DATA.h5 [--seed 0]

With ``--recovery E`` it measures instead why the weights fitted from the whole observed
trajectory (the tests' recovery set-up: episodes 0..E-1, full states, the equilibrium
likelihood, 1 start x 100 BFGS iterations) are not closer to the truth: the fit's
objective against the objective at the true parameters (below: the optimiser is not
the limit), the fit started at the truth (where the optimiser goes from there), the fit
without the prior (the prior's pull), and the same episodes demonstrated without
sampling noise (``sampling="mean"``, generated with the data's generation seed and size;
``--generate-seed``, ``--generate-episodes``).
"""

from __future__ import annotations

import argparse
import json

import torch

from madg.data import io
from madg.data.generate import GenerateSettings, generate
from madg.game.library import navigation_game
from madg.inverse.fit import InverseSettings, fit_private_parameters
from madg.inverse.known import (
    builder_for,
    empirical_prior,
    fit_dataset,
    observations,
    prior_weights,
    recovery,
)
from madg.solve.ilq import SolverSettings, solve_game


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="a crossing data set (madg generate --scenario crossing)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--recovery", type=int, default=0, metavar="E",
                    help="measure the whole-trajectory weight recovery on E episodes")
    ap.add_argument("--generate-seed", type=int, default=3)
    ap.add_argument("--generate-episodes", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.recovery:
        recovery_study(args.data, args.recovery, args.generate_seed, args.generate_episodes)
        return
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


def _summary(res, data, ep) -> dict:
    rec = recovery(res, data, ep)
    return {"goal_error_median_m": round(float(rec.goal_error.median()), 4),
            "weight_cosine_median": round(float(rec.weight_cosine.median()), 4),
            "weight_cosine_min": round(float(rec.weight_cosine.min()), 4),
            "loss_mean": round(float(res.loss.mean()), 5)}


def recovery_study(path: str, count: int, gen_seed: int, gen_episodes: int) -> None:
    """The measurements of ``--recovery`` (module docstring); prints one JSON line."""
    data = io.load(path) if path != "-" else generate(
        GenerateSettings(scenario="crossing", episodes=gen_episodes, seed=gen_seed))
    ep = torch.arange(count)
    full = InverseSettings(steps=100, starts=1, start_distances=(0.0,), learning_rate=0.05)
    obs = observations(data, ep, data.horizon)
    out: dict = {}
    fit = fit_dataset(data, ep, obs, full)
    out["fit"] = _summary(fit, data, ep)
    prior = empirical_prior(data, data.horizon, floor=full.prior_floor,
                            min_speed=full.frame_min_speed)
    truth = (data.params["goal"][ep], data.params["weights"][ep])
    args = (builder_for(data), obs, data.dt, data.dynamics, prior_weights(data))
    at_truth = fit_private_parameters(*args, InverseSettings(steps=0), initial=truth,
                                      prior=prior)
    out["truth"] = _summary(at_truth, data, ep)
    out["fit_below_truth_fraction"] = float((fit.loss < at_truth.loss).double().mean())
    from_truth = fit_private_parameters(*args, full, initial=truth, prior=prior)
    out["from_truth"] = _summary(from_truth, data, ep)
    out["no_prior"] = _summary(fit_dataset(data, ep, obs, full, prior=None), data, ep)
    mean = generate(GenerateSettings(scenario="crossing", episodes=gen_episodes, seed=gen_seed,
                                     sampling="mean"))
    same = bool(torch.equal(mean.params["weights"][ep], data.params["weights"][ep]))
    obs_m = observations(mean, ep, mean.horizon)
    out["noise_free"] = _summary(fit_dataset(mean, ep, obs_m, full), mean, ep)
    out["noise_free_same_parameters"] = same
    for k, v in out.items():
        print(f"{k:>28}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
