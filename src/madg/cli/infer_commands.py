"""Inverse-game commands: ``madg infer`` (known-features inverse game of a data set)."""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import tyro

from madg.cli.main import Command


@dataclass(frozen=True)
class InferSettings:
    """Fit every agent's goal and weights from the first K steps (known features)."""

    data: tyro.conf.Positional[Path]
    """The data set (HDF5), made by a known scenario (crossing, circle)."""
    observed: int = 10
    """K: steps 0..K are observed; the rest is predicted with the estimates."""
    split: str = "test"
    """Episodes: test, val, train or all."""
    out: Path | None = None
    """Where to write the estimates per (episode, agent) beside the true values (JSON)."""
    positions: bool = False
    """Observe positions only (else full states)."""
    noise: float = 0.0
    """Standard deviation (m) of Gaussian noise added to the observations."""
    missing: float = 0.0
    """Fraction of (step >= 2, agent) observations dropped (NaN, missing)."""
    loss: str = "auto"
    """likelihood, path or auto (the likelihood for full states without gaps)."""
    prior: Literal["auto", "empirical", "none"] = "auto"
    """The prior over goals and weights: "empirical" (the Gaussian of the training
    split's true parameters, goals in the agents' initial frames; an error if the data
    hold no training parameters), "none" (a weak log-weight prior, goals unconstrained),
    "auto" (empirical where the training split has parameters, else none, said so)."""
    starts: int = 1
    """Starts per episode (the prior's mean and sigma points, or goal guesses)."""
    steps: int = 32
    """Iterations (BFGS) or steps (Adam) per fit."""
    optimizer: Literal["bfgs", "adam"] = "bfgs"
    """Batched per-episode BFGS or Adam."""
    learning_rate: float = 0.05
    """Adam step size."""
    seed: int = 0
    """Seed of the observation noise and missing steps."""
    threads: int = 1
    """torch CPU threads (the fit's small batched operations run faster on one: on the
    shared 2-core machine two threads took 7x the wall clock of one, BENCHMARKS.md)."""
    json: bool = False
    """Print one JSON line instead of the summary."""


def infer(s: InferSettings) -> int:
    """Fit private goals and weights per episode and agent, then predict the rest."""
    import torch

    from madg.data.io import check_output, load, write_json
    from madg.data.scenarios import data_game
    from madg.errors import DataError, InvalidValueError, MadgError
    from madg.evaluate import metrics as M
    from madg.evaluate.baselines.oracle import continue_game, joint_states
    from madg.evaluate.protocol import check_observed, select_split
    from madg.inverse.fit import InverseSettings
    from madg.inverse.known import (
        check_known,
        empirical_prior,
        fit_dataset,
        has_train_params,
        observations,
        recovery,
    )

    if s.threads < 1:
        raise InvalidValueError(f"threads must be >= 1, got {s.threads}")
    if not 0 <= s.noise < math.inf:
        raise InvalidValueError(f"--noise must be a standard deviation >= 0, got {s.noise}")
    if not 0 <= s.missing <= 1:
        raise InvalidValueError(f"--missing must be a fraction in [0, 1], got {s.missing}")
    if s.out is not None:  # before any work; the data file itself is refused
        check_output(s.out, overwrite=True, inputs=[s.data])
    torch.set_num_threads(s.threads)
    data = load(s.data)
    check_known(data)
    check_observed(s.observed, data.horizon)  # DataError: one line
    index = select_split(data, s.split)
    spec = data.generation
    if spec is None:
        raise DataError(f"{s.data}: the data set does not say how it was generated; the "
                        "known-features inverse game needs its scenario's settings")
    tau = spec.temperature if spec.temperature is not None else 0.2
    use_prior = s.prior == "empirical" or (s.prior == "auto" and has_train_params(data))
    if s.prior == "auto" and not use_prior:
        print(f"{s.data}: no training parameters, so no empirical prior (weak log-weight "
              "prior only)", file=sys.stderr)
    settings = InverseSettings(loss=s.loss, optimizer=s.optimizer, starts=s.starts,
                               steps=s.steps, learning_rate=s.learning_rate,
                               noise=max(s.noise, 0.05), temperature=float(tau),
                               empirical_prior=use_prior)
    t0 = time.perf_counter()
    obs = observations(data, index, s.observed, positions=s.positions, noise=s.noise,
                       missing=s.missing, seed=s.seed)
    # The prior's frames come from the training episodes observed as these are (same k,
    # kind, noise and gaps; another seed); DataError when there are no training params.
    prior = empirical_prior(data, s.observed, s.positions, s.noise, s.missing, s.seed,
                            settings.prior_floor, settings.frame_min_speed) if use_prior else None
    res = fit_dataset(data, index, obs, settings, prior=prior)
    k = s.observed
    game = data_game(data, index, weights=res.weights, goals=res.goals)
    xk = data.states[index, k] if not s.positions else None
    if xk is None:  # positions only: the state at k from the last two observed positions
        p = obs[:, k - 1 : k + 1]
        xk = torch.cat([p[:, 1], (p[:, 1] - p[:, 0]) / data.dt], -1)
        xk = torch.where(torch.isfinite(xk), xk, data.states[index, k] * float("nan"))
        if not bool(torch.isfinite(xk).all()):
            raise MadgError("steps K-1 and K must be observed to predict from x_K")
    steps = data.horizon - k
    pred = continue_game(game, joint_states(xk.to(torch.float64)), k, steps, None,
                         settings.solver)
    pred = pred.reshape(pred.shape[0], steps, data.num_agents, -1)
    seconds = time.perf_counter() - t0
    target = data.states[index, k + 1 :]
    rec = recovery(res, data, index)
    ade, fde = float(M.ade(pred, target)), float(M.fde(pred, target))
    reach = float(M.goal_reach_rate(pred, data.params["goal"][index], 0.5))
    q = torch.tensor([0.1, 0.5, 0.9], dtype=rec.goal_error.dtype)
    gq = torch.quantile(rec.goal_error.flatten(), q).tolist()
    summary = {
        "episodes": int(index.numel()),
        "observed": k,
        "loss": res.loss_kind,
        "prior": "empirical" if prior is not None else "none",
        "starts": s.starts,
        "steps": s.steps,
        "goal_error_median": gq[1],
        "goal_error_p10": gq[0],
        "goal_error_p90": gq[2],
        "weight_cosine_median": float(rec.weight_cosine.median()),
        "ade": ade,
        "fde": fde,
        "goal_reach": reach,
        "unconverged": int((~res.converged).sum()),
        "seconds": seconds,
    }
    if s.out is not None:
        rows = []
        for e in range(index.numel()):
            for i in range(data.num_agents):
                rows.append({
                    "episode": int(index[e]), "agent": i,
                    "goal": res.goals[e, i].tolist(),
                    "goal_true": data.params["goal"][index[e], i].tolist(),
                    "weights": res.weights[e, i].tolist(),
                    "weights_true": data.params["weights"][index[e], i].tolist(),
                    "goal_error": float(rec.goal_error[e, i]),
                    "weight_cosine": float(rec.weight_cosine[e, i]),
                    "converged": bool(res.converged[e]),
                })
        write_json(s.out, {"summary": summary, "settings": {**asdict(s), "data": str(s.data),
                                                            "out": str(s.out)},
                           "weight_names": list(data.weight_names), "estimates": rows})
    if s.json:
        print(json.dumps(summary))
        return 0
    print(f"inverse game (known features), {summary['episodes']} episodes, K = {k}, "
          f"{res.loss_kind} loss, {summary['prior']} prior, {seconds:.1f} s")
    print(f"goal error (m): p10 {gq[0]:.3f}, median {gq[1]:.3f}, p90 {gq[2]:.3f}")
    print(f"weight cosine: median {summary['weight_cosine_median']:.4f}")
    print(f"prediction of steps {k + 1}..{data.horizon}: ADE {ade:.3f} m, FDE {fde:.3f} m, "
          f"goal reach {reach:.1%}")
    if summary["unconverged"]:
        print(f"{summary['unconverged']} episodes did not converge (flagged in the output)")
    return 0


COMMANDS = {"infer": Command(InferSettings, infer)}
