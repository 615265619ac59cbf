"""Data generation: episodes simulated from the ECE policies of the solver.

Boundedly rational agents sample their controls from the entropic cost equilibrium of
their game (Mehr et al. 2023, Thm. 1): u_t ~ N(-P_t x_t - a_t, Sigma_t) with
Sigma_t = tau (R^ii + B^i' Z^i_{t+1} B^i)^-1, or, as the prior work did, from the Nash
mean plus isotropic noise. Two modes:

* ``full``: one full-horizon solve per episode, rolled out with closed-loop feedback;
* ``receding``: a ``window``-step game re-solved at every step from the current state,
  warm started by the previous solution shifted one step (the prior work's data).

All episodes of a run (or of a batch of ``batch_size``) are solved together.

Reproducibility: every random number of episode e comes from generators seeded by a hash
of (seed, e): its scenario draws, its agent identities and its simulation noise (drawn
up front, (T, M) per episode). The solver treats the games of a batch independently, so
an episode's numbers do not depend on which other episodes share its batch, and a shard
``I/N`` of a run is exactly the same episodes made in the whole run.

Games whose solve does not converge are retried (the scenario's next warm start and
twice the iterations per retry); those still not converged are dropped and counted in
the statistics, never kept.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.data.randomness import (
    episode_draws,
    episode_noise,
    identity_uniforms,
    split_assignment,
    stream_seed,
)
from madg.data.scenarios import Episodes, Scenario, get_scenario
from madg.data.spec import SPEC_KEY, GenerationSpec
from madg.data.stats import quality_stats
from madg.errors import DataError, MadgError
from madg.solve.ilq import SolverSettings
from madg.solve.simulate import (
    DrawnNoise,
    Rollout,
    Sampling,
    policy_rollout,
    receding_horizon,
    solve_retrying,
)

EXECUTION_ONLY = frozenset({"batch_size", "threads"})
"""GenerateSettings fields that do not change the data (not stored in the file)."""

Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): called as generation advances (for a progress bar)."""


@dataclass(frozen=True)
class GenerateSettings:
    """What to generate: the scenario, how many episodes, how agents sample, the split."""

    scenario: str = "crossing"
    """Scenario: crossing (two double integrators), maxent-madg (the prior work's
    unicycles) or circle (N agents heading for the opposite point)."""
    episodes: int = 500
    """Number of episodes of the whole run (a shard makes a slice of them)."""
    seed: int = 0
    """Seed of every random draw (episode e uses generators seeded from (seed, e))."""
    agents: int | None = None
    """Number of agents (circle: default 4; maxent-madg: 2 or 3; crossing: 2)."""
    horizon: int | None = None
    """Simulated steps per episode (default: the scenario's, 60)."""
    dt: float | None = None
    """Time step in seconds (default: the scenario's, 0.1)."""
    mode: Literal["default", "full", "receding"] = "default"
    """full: one full-horizon solve with closed-loop feedback; receding: a window
    re-solved every step; default: the scenario's (maxent-madg receding, others full)."""
    window: int = 10
    """Steps of the re-solved game in receding mode."""
    temperature: float | None = None
    """ECE temperature tau (default: the scenario's, 0.2 for crossing and circle)."""
    sampling: Literal["default", "ece", "isotropic", "mean"] = "default"
    """Control sampling: ece (the ECE covariance at the temperature), isotropic (mean
    plus N(0, control_noise^2 I), the prior work's), mean (deterministic Nash); default:
    the scenario's (maxent-madg isotropic, others ece)."""
    control_noise: float | None = None
    """Standard deviation of isotropic control noise (default: the scenario's, 1.0)."""
    process_noise: float = 0.0
    """Standard deviation of additive state noise per step."""
    population: int | None = None
    """Number of agent identities with fixed weights (none: weights drawn per episode)."""
    random_initial: bool = False
    """maxent-madg: perturb the prior work's fixed initial state per episode."""
    options: str = ""
    """Scenario parameters as a JSON object, e.g. '{"path_length": [5, 7]}' (see
    docs/data-format.md for each scenario's parameters and their defaults)."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Fractions of train, validation and test episodes (a seeded split by episode)."""
    shard: str | None = None
    """Make only the slice I/N (0 <= I < N) of the run's episodes, e.g. 0/4."""
    max_iterations: int = 50
    """Most LQ solves per game (each retry doubles it)."""
    tolerance: float = 1e-3
    """Convergence tolerance of the solver's equilibrium residual max_t ||a_t||_inf, in
    control units (1e-2 makes maxent-madg about 20% faster and is still 1% of its noise)."""
    retries: int = 2
    """Retries of games that did not converge before they are dropped."""
    batch_size: int = 0
    """Episodes solved together (0: all episodes of the run in one batch); does not
    change the data."""
    threads: int = 1
    """Torch CPU threads during generation (0: torch's default). One is the safe choice
    on a shared machine (intra-op threads lose much when the cores are busy); on an
    idle 2-core machine two make the big batches of a full-horizon run ~1.5x faster.
    Does not change the data."""


@dataclass(frozen=True)
class Plan:
    """Settings resolved against the scenario: everything generation needs.

    Attributes:
        settings: the settings as given.
        scenario: the scenario.
        config: the scenario's configuration (its parameters, overrides applied).
        mode, temperature, sampling, control_noise: resolved generation choices.
        episodes: global indices of the episodes to make (the shard's slice).
    """

    settings: GenerateSettings
    scenario: Scenario
    config: Any
    mode: str
    temperature: float
    sampling: str
    control_noise: float
    episodes: range

    def as_json(self) -> dict[str, Any]:
        """The resolved settings (JSON-serialisable), stored with the data."""
        # Only what determines the data: not a command's output path, nor the batch size
        # and thread count (shards made with other values still merge).
        s = {f.name: getattr(self.settings, f.name) for f in fields(GenerateSettings)
             if f.name not in EXECUTION_ONLY}
        s["split"] = list(s["split"])
        s.update(mode=self.mode, temperature=self.temperature, sampling=self.sampling,
                 control_noise=self.control_noise)
        cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.config).items()}
        return {"generate": s, "scenario": cfg, SPEC_KEY: self.spec().as_json()}

    def spec(self) -> GenerationSpec:
        """The typed record of this generation stored with the data (madg.data.spec)."""
        window = self.settings.window if self.mode == "receding" else None
        return GenerationSpec(self.scenario.name, self.config, self.mode, window,
                              self.sampling, self.temperature, self.control_noise)


def parse_shard(shard: str | None) -> tuple[int, int]:
    """``"I/N"`` -> (I, N); None -> (0, 1)."""
    if shard is None:
        return 0, 1
    try:
        i_s, n_s = shard.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise MadgError(f"shard must be I/N with integers 0 <= I < N, got {shard!r}") from None
    if n < 1 or not 0 <= i < n:
        raise MadgError(f"shard must be I/N with 0 <= I < N, got {shard!r}")
    return i, n


def shard_range(episodes: int, shard: str | None) -> range:
    """The episodes of shard I/N of a run of ``episodes``: a contiguous slice."""
    i, n = parse_shard(shard)
    return range(i * episodes // n, (i + 1) * episodes // n)


def parse_options(text: str) -> dict[str, Any]:
    """Scenario options ``text`` (a JSON object, or empty) as a dict; MadgError where it
    is not a JSON object (the scenario checks the names and values)."""
    try:
        options = json.loads(text) if text.strip() else {}
    except json.JSONDecodeError as e:
        raise MadgError(f"options must be a JSON object: {e}") from None
    if not isinstance(options, dict):
        raise MadgError(f"options must be a JSON object, got {text!r}")
    return options


def resolve(settings: GenerateSettings) -> Plan:
    """Check the settings and resolve the scenario's defaults; raises MadgError naming
    the first impossible parameter (before any work is done)."""
    s = settings
    scenario = get_scenario(s.scenario)
    if s.episodes < 1:
        raise MadgError(f"episodes must be >= 1, got {s.episodes}")
    options = parse_options(s.options)
    cfg = scenario.configure(
        options,
        num_agents=s.agents,
        horizon=s.horizon,
        dt=s.dt,
        random_initial=True if s.random_initial else None,
    )
    mode = scenario.mode if s.mode == "default" else s.mode
    sampling = scenario.sampling if s.sampling == "default" else s.sampling
    temperature = scenario.temperature if s.temperature is None else s.temperature
    noise = scenario.control_noise if s.control_noise is None else s.control_noise
    for name, v in (("temperature", temperature), ("control_noise", noise),
                    ("process_noise", s.process_noise), ("tolerance", s.tolerance)):
        if not math.isfinite(v):
            raise MadgError(f"{name} must be a finite number, got {v}")
    if temperature < 0:
        raise MadgError(f"temperature must be >= 0, got {temperature}")
    if noise < 0:
        raise MadgError(f"control_noise must be >= 0, got {noise}")
    if s.process_noise < 0:
        raise MadgError(f"process_noise must be >= 0, got {s.process_noise}")
    if sampling == "ece" and temperature == 0:
        sampling = "mean"
    if mode == "receding" and s.window < 1:
        raise MadgError(f"window must be >= 1, got {s.window}")
    if s.population is not None:
        if not scenario.population:
            raise MadgError(f"scenario {scenario.name!r} has fixed weights; --population is "
                            "not available for it")
        if s.population < cfg.num_agents:
            raise MadgError(f"population must have at least the {cfg.num_agents} agents of an "
                            f"episode, got {s.population}")
    if (len(s.split) != 3 or not all(math.isfinite(f) for f in s.split) or min(s.split) < 0
            or abs(sum(s.split) - 1.0) > 1e-6):
        raise MadgError(f"split must be three fractions >= 0 that sum to 1, got {s.split}")
    if s.max_iterations < 1:
        raise MadgError(f"max_iterations must be >= 1, got {s.max_iterations}")
    if not s.tolerance > 0:
        raise MadgError(f"tolerance must be > 0, got {s.tolerance}")
    if s.retries < 0:
        raise MadgError(f"retries must be >= 0, got {s.retries}")
    if s.batch_size < 0:
        raise MadgError(f"batch_size must be >= 0, got {s.batch_size}")
    if s.threads < 0:
        raise MadgError(f"threads must be >= 0, got {s.threads}")
    if parse_shard(s.shard)[1] > s.episodes:
        raise MadgError(f"shard {s.shard} splits {s.episodes} episodes into more shards than "
                        "episodes")
    plan = Plan(s, scenario, cfg, mode, float(temperature), sampling, float(noise),
                shard_range(s.episodes, s.shard))
    from madg.data.memory import check_memory

    check_memory(plan)
    return plan


# ---- simulation ------------------------------------------------------------------------


def _full(ep: Episodes, solver: SolverSettings, retries: int, sampling: Sampling,
          noise: DrawnNoise, process_noise: float, progress: Callable[[], None]) -> Rollout:
    """One full-horizon solve per episode (retried on the scenario's next warm start with
    twice the iterations), then a closed-loop rollout of the sampled ECE policy with each
    episode's pre-drawn noise (a batch-wide stream would tie an episode's numbers to its
    batch)."""
    out = solve_retrying(ep.game, ep.x0, solver, retries, ep.warm_starts, on_solve=progress)
    sol = out.solution
    states, controls = policy_rollout(ep.game, sol, ep.x0, sampling, noise, process_noise)
    return Rollout(states, controls, sol.converged, sol.iterations, out.retried)


def _receding(ep: Episodes, steps: int, window: int, solver: SolverSettings, retries: int,
              sampling: Sampling, noise: DrawnNoise, process_noise: float,
              progress: Callable[[], None]) -> Rollout:
    """Receding horizon (:func:`madg.solve.simulate.receding_horizon`): the first solve
    starts from the scenario's warm start cut to the window; unconverged solves are
    retried at once with twice the iterations per retry."""
    warm = ep.warm_starts[0][:, :window] if ep.warm_starts else None
    return receding_horizon(ep.game, ep.x0, steps, window, solver, sampling, noise,
                            process_noise=process_noise, retries=retries, warm_start=warm,
                            callback=lambda _s: progress())


# ---- the run ------------------------------------------------------------------------------


def generate(settings: GenerateSettings, progress: Progress | None = None) -> Dataset:
    """Generate the data set (or the shard) that ``settings`` describe.

    Returns a :class:`~madg.data.Dataset` of the converged episodes with their global
    ``episode_index``, split, private parameters and quality statistics (including how
    many episodes were retried and dropped)."""
    plan = resolve(settings)
    s = plan.settings
    old_threads = torch.get_num_threads()
    if s.threads > 0:
        torch.set_num_threads(s.threads)
    try:
        return _generate(plan, progress)
    finally:
        torch.set_num_threads(old_threads)


def _generate(plan: Plan, progress: Progress | None) -> Dataset:
    s, sc, cfg = plan.settings, plan.scenario, plan.config
    N, T = cfg.num_agents, cfg.horizon
    episodes = list(plan.episodes)
    solver = SolverSettings(max_iterations=s.max_iterations, tolerance=s.tolerance,
                            temperature=plan.temperature if plan.sampling == "ece" else 0.0)
    identity_w = None
    if s.population is not None:
        identity_w = sc.weights_from_uniform(cfg, identity_uniforms(s.seed, s.population))
    split_all = split_assignment(s.seed, s.episodes, s.split)
    # ECE: the solver's covariances as they are (it solves at the sampling temperature).
    sampling = Sampling(covariance_scale=1.0 if plan.sampling == "ece" else None,
                        std=plan.control_noise if plan.sampling == "isotropic" else None)
    batch = s.batch_size or max(len(episodes), 1)
    chunks = [episodes[i : i + batch] for i in range(0, len(episodes), batch)]
    # Progress units: per chunk, the solve and each retry (full) or each step (receding).
    per_chunk = T if plan.mode == "receding" else 1 + s.retries
    units = per_chunk * len(chunks)
    done = 0
    stage = "solving" if plan.mode == "full" else "receding-horizon steps"

    def tick(to: int | None = None) -> None:
        nonlocal done
        done = min(done + 1 if to is None else to, units)
        if progress is not None:
            progress(stage, done, units)

    parts: list[tuple[list[int], Rollout, Episodes, Tensor | None]] = []
    for c, chunk in enumerate(chunks):
        u, ids = episode_draws(s.seed, chunk, sc.draws(cfg), s.population, N)
        weights = None if ids is None or identity_w is None else identity_w[ids]
        # The game's horizon: the re-solved window (receding) or the whole episode.
        ep = sc.build(cfg, u, weights, s.window if plan.mode == "receding" else T)
        M, n = ep.game.control_dim, ep.game.state_dim
        eps, proc = episode_noise(s.seed, chunk, T, M, n, s.process_noise > 0)
        noise = DrawnNoise(eps, proc)
        if plan.mode == "full":
            out = _full(ep, solver, s.retries, sampling, noise, s.process_noise, tick)
            tick((c + 1) * per_chunk)  # retries that were not needed
        else:
            out = _receding(ep, T, s.window, solver, s.retries, sampling, noise,
                            s.process_noise, tick)
        parts.append((chunk, out, ep, ids))

    return _assemble(plan, parts, split_all, N)


def _assemble(plan: Plan, parts: list[tuple[list[int], Rollout, Episodes, Tensor | None]],
              split_all: Tensor, N: int) -> Dataset:
    s, sc, cfg = plan.settings, plan.scenario, plan.config
    states, controls, index, ids_all = [], [], [], []
    params: dict[str, list[Tensor]] = {}
    dropped: list[int] = []
    retried = first_try = iterations = 0
    for chunk, out, ep, ids in parts:
        keep = out.converged
        idx = torch.tensor(chunk, dtype=torch.int64)
        dropped += idx[~keep].tolist()
        was_retried = torch.zeros_like(keep) if out.retried is None else out.retried
        retried += int(was_retried.sum())
        first_try += int((keep & ~was_retried).sum())
        iterations += int(out.iterations.sum())
        B = len(chunk)
        x, u = out.states[keep], out.controls[keep]
        states.append(x.reshape(*x.shape[:2], N, x.shape[2] // N))
        controls.append(u.reshape(*u.shape[:2], N, u.shape[2] // N))
        index.append(idx[keep])
        for k, v in ep.params.items():
            params.setdefault(k, []).append(v.reshape(B, N, -1)[keep])
        if ids is not None:
            ids_all.append(ids[keep])
    episode_index = torch.cat(index)
    kept = int(episode_index.numel())
    if kept == 0:
        raise DataError(f"no episode converged (all {len(plan.episodes)} dropped); try more "
                        "--max-iterations or --retries, or other scenario options")
    generation = {
        "requested": len(plan.episodes),
        "generated": kept,
        "dropped": len(dropped),
        "dropped_episodes": dropped,
        "retried": retried,
        "converged_first_try": first_try,
        "solver_iterations": iterations,
        "episode_ranges": [[plan.episodes.start, plan.episodes.stop]],
    }
    ds = Dataset(
        states=torch.cat(states),
        controls=torch.cat(controls),
        params={k: torch.cat(v) for k, v in params.items()},
        split=split_all[episode_index],
        dt=float(cfg.dt),
        dynamics=sc.dynamics,
        scenario=sc.name,
        settings=plan.as_json(),
        agent_ids=torch.cat(ids_all) if ids_all else None,
        weight_names=tuple(sc.weight_names(cfg)),
        seed=s.seed,
        episode_index=episode_index,
    )
    return with_stats(ds, generation)


def with_stats(ds: Dataset, generation: Mapping[str, Any] | None = None) -> Dataset:
    """The data set with its quality statistics (and generation counts) computed."""
    stats = quality_stats(ds)
    if generation is not None:
        stats["generation"] = dict(generation)
    return replace(ds, stats=stats)


__all__ = [
    "GenerateSettings",
    "Plan",
    "episode_draws",
    "episode_noise",
    "generate",
    "parse_shard",
    "resolve",
    "shard_range",
    "split_assignment",
    "stream_seed",
    "with_stats",
]
