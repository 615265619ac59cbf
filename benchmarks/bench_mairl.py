"""MA-IRL on the prior work's setting: recover MaxEnt-MADG's weights from 200 demonstrations.

The demonstrations are the prior work's data set (notes section 3): two unicycles from
the fixed crossing state, costs (tracking, control effort, collision) with weights
[1, 1, 8 | 0.5, 0.5, 10], N(0, I) control noise, 60 steps. ``--mode receding`` (the
prior work's) re-solves a 10-step game every step, for the data and for MA-IRL's model
rollouts alike; ``--mode closed_loop`` solves the 60-step game once and samples its
feedback policy (about 100 times cheaper per rollout). MA-IRL runs with the prior work's
step rule from all-ones weights. Prints one JSON line: per-agent cosine similarity of
recovered and true weights (target >= 0.99; the prior work reported about 0.9999), the
weights, and the runtimes. Usage:

    .venv/bin/python benchmarks/bench_mairl.py [--mode receding|closed_loop]
        [--demos 200] [--iterations 40] [--rollouts 20] [--schedule in_turn] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from madg.evaluate.baselines.mairl import Demonstrations, MAIRLSettings, RolloutSettings, mairl
from madg.evaluate.baselines.oracle import straight_reference
from madg.evaluate.metrics import cosine_similarity
from madg.game.library import MAXENT_MADG_WEIGHTS, MAXENT_MADG_X0, maxent_madg_game
from madg.solve import simulate, simulate_receding, solve_game

STEPS, WINDOW, DT = 60, 10, 0.1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("receding", "closed_loop"), default="receding")
    ap.add_argument("--demos", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--schedule", choices=("in_turn", "simultaneous"), default="in_turn")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="20 demos, 3 iterations, 4 rollouts")
    args = ap.parse_args()
    if args.quick:
        args.demos, args.iterations, args.rollouts = 20, 3, 4
    torch.set_num_threads(args.threads)

    f64 = torch.float64
    x0 = torch.tensor(MAXENT_MADG_X0[2], dtype=f64).unsqueeze(0)
    true = torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=f64).unsqueeze(0)
    ref = straight_reference(x0, STEPS + WINDOW, DT)
    horizon = WINDOW if args.mode == "receding" else STEPS

    def game(weights: torch.Tensor, goals: torch.Tensor | None = None):
        b = weights.shape[0]
        return maxent_madg_game(x0.expand(b, -1), weights, horizon=horizon, dt=DT,
                                reference=ref.expand(b, -1, -1))

    start = time.perf_counter()
    rep = torch.zeros(args.demos, dtype=torch.long)
    gen = torch.Generator().manual_seed(args.seed)
    if args.mode == "receding":
        roll = simulate_receding(game(true).select(rep), x0.expand(args.demos, -1), steps=STEPS,
                                 window=WINDOW, control_noise=1.0, generator=gen)
    else:
        g = game(true)
        sol = solve_game(g, x0)
        roll = simulate(g.select(rep), sol.select(rep), control_noise=1.0, generator=gen)
    demo_s = time.perf_counter() - start
    demos = Demonstrations(roll.states.unsqueeze(0), roll.controls.unsqueeze(0))

    settings = MAIRLSettings(
        iterations=args.iterations,
        schedule=args.schedule,
        seed=args.seed + 1,
        rollout=RolloutSettings(mode=args.mode, window=WINDOW, rollouts=args.rollouts,
                                control_noise=1.0),
    )
    res = mairl(demos, game, torch.ones(2, 3, dtype=f64), settings)
    cos = cosine_similarity(res.weights, true)[0]
    hist = cosine_similarity(res.weight_history, true)[:, 0]  # (I+1, N)
    reached = [(hist[:, i] >= 0.99).nonzero().flatten() for i in range(2)]
    out = {
        "mode": args.mode,
        "demos": args.demos,
        "iterations": args.iterations,
        "rollouts": args.rollouts,
        "schedule": args.schedule,
        "cosine": [round(float(c), 6) for c in cos],
        "weights": [[round(float(v), 4) for v in w] for w in res.weights[0]],
        "normalized_weights": [[round(float(v), 4) for v in w / w.norm()] for w in res.weights[0]],
        "true_normalized": [[round(float(v), 4) for v in w / w.norm()] for w in true[0]],
        "first_iteration_cosine_ge_0.99": [int(r[0]) if r.numel() else None for r in reached],
        "final_relative_mismatch": [[round(float(v), 4) for v in m] for m in res.mismatch[-1, 0]],
        "solver_converged_fraction": round(res.converged, 4),
        "demo_generation_s": round(demo_s, 2),
        "mairl_s": round(res.runtime_s, 2),
        "mairl_s_per_iteration": round(res.runtime_s / max(args.iterations, 1), 3),
        "threads": args.threads,
    }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
