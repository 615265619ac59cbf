"""MA-IRL, the inverse solution of MaxEnt-MADG (Mehr et al., T-RO 2023), and an
extension that also learns each agent's goal.

Agent i's cost is c_i = theta_i . phi_i(x, u, t) on known features with non-negative
weights theta_i. Under the maximum-entropy model a trajectory is likely in proportion
to exp(-C_i), C_i = sum_t c_i, so the gradient of the demonstrations' negative
log-likelihood in theta_i is the feature-count mismatch

    Phi_demo_i - E_theta[Phi_i],

Phi being the feature counts of a trajectory (state features summed over t = 0..T,
control features over t = 0..T-1), Phi_demo their mean over the demonstrations, and
E_theta estimated from fresh rollouts of the game under the current weights, generated
the way the data were (receding-horizon re-planning or the closed-loop ECE policy, with
the same noise). The prior work's update at iteration k, agents in turn
(``/shared/reference/maxent-madg.md`` section 4):

    theta_i <- max(0, theta_i - eta_k (Phi_demo_i - Phi_model_i) / s_i),
    s_i = Phi_demo_i / 100,  eta_k = eta_0 / (1 + 0.1 k),  eta_0 = 0.01.

The scaled step is the relative feature mismatch times 100 eta_k, so features of very
different magnitude move alike. Only the direction of each theta_i is identifiable when
the noise does not depend on the weights: compare recovered and true weights by cosine
similarity (:func:`madg.evaluate.metrics.cosine_similarity`).

Goal extension. A goal-distance cost needs the goal g_i, which the prior work had to be
given (the paper's "blind spot"). The same likelihood's gradient in g_i is

    E_demo[sum_t dc_i/dg_i] - E_theta[sum_t dc_i/dg_i],

computed by autodiff on the demonstrations and on the same rollouts; the goal moves by
-eta^g_k times it divided by sigma_i = E_demo[sum_t ||dc_i/dg_i||] (a dimensionless step
of at most 2), with eta^g_k = eta^g_0 / (1 + 0.1 k) in metres.

The demonstrations and game of a data set, and MA-IRL as a predictor of the protocol,
are in :mod:`madg.evaluate.baselines.mairl_predictor`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from madg.errors import DataError, InvalidValueError, ShapeError
from madg.game.game import Game
from madg.solve.ilq import SolverSettings, solve_game
from madg.solve.simulate import simulate, simulate_receding

#: builds the batch of B games from weights (B, N, K) and goals (B, N, 2) or None.
GameBuilder = Callable[[Tensor, Tensor | None], Game]


@dataclass(frozen=True)
class Demonstrations:
    """D demonstrations of each of B inverse problems, all from the problem's one
    initial state.

    Attributes:
        states: (B, D, T+1, n) joint states.
        controls: (B, D, T, M) joint controls (those applied, noise included).
    """

    states: Tensor
    controls: Tensor

    def __post_init__(self) -> None:
        s, u = self.states, self.controls
        if s.ndim != 4 or u.ndim != 4 or s.shape[:2] != u.shape[:2] or u.shape[2] != s.shape[2] - 1:
            raise ShapeError(
                f"demonstrations need states (B, D, T+1, n) and controls (B, D, T, M), got "
                f"{tuple(s.shape)} and {tuple(u.shape)}"
            )
        if not torch.allclose(s[:, :, 0], s[:, :1, 0].expand_as(s[:, :, 0]), atol=1e-9):
            raise DataError("all demonstrations of an inverse problem must share its initial state")

    @property
    def x0(self) -> Tensor:
        """(B, n) each problem's initial state."""
        return self.states[:, 0, 0]

    @property
    def horizon(self) -> int:
        return int(self.controls.shape[2])

    @property
    def num_problems(self) -> int:
        return int(self.states.shape[0])

    @property
    def num_demos(self) -> int:
        return int(self.states.shape[1])


@dataclass(frozen=True)
class FeatureCounts:
    """Feature counts of S trajectories of a game with N agents and K features each.

    Attributes:
        counts: (S, N, K) Phi: state features summed over t = 0..T, control features
            over t = 0..T-1 (features with ``u=None`` at T are 0, see FeatureCost).
        goal_gradient: (S, N, 2) sum_t dc_i/dg_i, or None.
        goal_gradient_norm: (S, N) sum_t ||dc_i/dg_i||, or None.
    """

    counts: Tensor
    goal_gradient: Tensor | None = None
    goal_gradient_norm: Tensor | None = None


def _params_over_time(game: Game, i: int, S: int, steps: Tensor) -> dict[str, Tensor]:
    """Agent i's parameters at steps (L,) for S samples, flattened to (S L, ...)."""
    L = int(steps.numel())
    out = {}
    for k, v in game.params[i].items():
        if v.shape[0] == 1:
            v = v.expand(S, *v.shape[1:])
        elif v.shape[0] != S:
            raise ShapeError(f"params[{i}][{k!r}] has batch {v.shape[0]} for {S} trajectories")
        if k in game.time_varying:
            v = v.index_select(1, steps.clamp(max=v.shape[1] - 1).to(v.device))
        else:
            v = v.unsqueeze(1).expand(S, L, *v.shape[1:])
        out[k] = v.reshape(S * L, *v.shape[2:])
    return out


def feature_counts(
    game: Game, states: Tensor, controls: Tensor, goal_gradient: bool = False
) -> FeatureCounts:
    """Feature counts of trajectories states (S, T+1, n), controls (S, T, M) under the
    agents' feature costs (game batch S or 1; time-varying parameters from step 0)."""
    S, T1, n = states.shape
    T = T1 - 1
    if controls.shape[:2] != (S, T):
        raise ShapeError(
            f"controls {tuple(controls.shape)} do not match states {tuple(states.shape)}"
        )
    x_run = states[:, :T].reshape(S * T, n)
    u_run = controls.reshape(S * T, -1)
    x_end = states[:, T]
    t_run = torch.arange(T, dtype=states.dtype, device=states.device).repeat(S)
    t_end = torch.full((S,), float(T), dtype=states.dtype, device=states.device)
    counts, grads, norms = [], [], []
    for i, agent in enumerate(game.agents):
        cost = agent.cost
        values = getattr(cost, "feature_values", None)
        if values is None:
            raise InvalidValueError(f"MA-IRL needs agents with feature costs; agent {i} has "
                            f"{type(cost).__name__}")
        p_run = _params_over_time(game, i, S, torch.arange(T))
        p_end = _params_over_time(game, i, S, torch.tensor([T]))
        want = goal_gradient and "goal" in p_run
        if want:
            p_run["goal"] = p_run["goal"].detach().clone().requires_grad_(True)
            p_end["goal"] = p_end["goal"].detach().clone().requires_grad_(True)
        with torch.set_grad_enabled(want):
            run = values(x_run, u_run, t_run, p_run).reshape(S, T, -1)
            end = values(x_end, None, t_end, p_end)
            counts.append((run.sum(1) + end).detach())
            if want:
                total = (run * p_run["weights"].reshape(S, T, -1)).sum() + (
                    end * p_end["weights"]).sum()
                g_run, g_end = torch.autograd.grad(total, [p_run["goal"], p_end["goal"]])
                g_run = g_run.reshape(S, T, 2)
                grads.append(g_run.sum(1) + g_end)
                norms.append(g_run.norm(dim=-1).sum(1) + g_end.norm(dim=-1))
    if goal_gradient and len(grads) != len(counts):
        raise InvalidValueError(
            "learning goals needs every agent's cost to take a 'goal' parameter")
    return FeatureCounts(
        counts=torch.stack(counts, dim=1),
        goal_gradient=torch.stack(grads, dim=1) if grads else None,
        goal_gradient_norm=torch.stack(norms, dim=1) if norms else None,
    )


@dataclass(frozen=True)
class RolloutSettings:
    """How MA-IRL samples the model's trajectories (match how the data were made)."""

    mode: str = "receding"
    """"receding": re-solve a ``window``-step game every step (MaxEnt-MADG's data);
    "closed_loop": one solve of the ``horizon``-step game, then the sampled ECE feedback
    policy along it."""
    window: int = 10
    """Receding window (steps)."""
    horizon: int | None = None
    """Closed-loop planning horizon; None: the demonstrations' length T."""
    rollouts: int = 20
    """Rollouts per estimate of the model's feature expectations (prior work: 10-50)."""
    control_noise: float | None = 1.0
    """Standard deviation of isotropic control noise added to the mean control (the prior
    work's N(0, I)); None: sample the ECE covariance at ``temperature``."""
    temperature: float | None = None
    """ECE temperature of the samples when ``control_noise`` is None (None: the solver's)."""
    solver: SolverSettings = field(default_factory=SolverSettings)
    """Solver settings of every solve."""

    def __post_init__(self) -> None:
        if self.mode not in ("receding", "closed_loop"):
            raise InvalidValueError(
                f"unknown rollout mode {self.mode!r}; choose receding or closed_loop")
        if self.rollouts < 1 or self.window < 1:
            raise InvalidValueError("rollouts and window must be >= 1")


@dataclass(frozen=True)
class MAIRLSettings:
    """Settings of :func:`mairl` (defaults: the prior work's)."""

    iterations: int = 200
    """Outer iterations k (the prior work ran up to a few thousand)."""
    step_size: float = 0.01
    """eta_0 of the weight step eta_k = eta_0 / (1 + decay k)."""
    decay: float = 0.1
    """Step decay rate (0.1 in the prior work)."""
    feature_scale: float = 100.0
    """s = Phi_demo / feature_scale scales each feature's gradient."""
    schedule: str = "in_turn"
    """"in_turn": fresh rollouts before each agent's update (the prior work);
    "simultaneous": one set of rollouts updates every agent (half the solves for N = 2)."""
    min_weight: float = 0.0
    """Projection floor of the weights (0: non-negative, as in the prior work)."""
    fixed_features: tuple[str, ...] = ()
    """Features whose weights keep their initial values (e.g. a fixed regulariser)."""
    learn_goals: bool = False
    """Also learn each agent's goal (the extension)."""
    goal_step: float = 1.0
    """eta^g_0 (m) of the goal step."""
    rollout: RolloutSettings = field(default_factory=RolloutSettings)
    """How the model's trajectories are sampled."""
    seed: int = 0
    """Seed of the rollout noise."""

    def __post_init__(self) -> None:
        if self.iterations < 0 or not self.step_size >= 0 or not self.feature_scale > 0:
            raise InvalidValueError("iterations, step_size must be >= 0 and feature_scale > 0")
        if self.schedule not in ("in_turn", "simultaneous"):
            raise InvalidValueError(
                f"unknown schedule {self.schedule!r}; choose in_turn or simultaneous")


@dataclass(frozen=True)
class MAIRLResult:
    """Recovered parameters and the optimisation's history.

    Attributes:
        weights: (B, N, K) recovered weights.
        goals: (B, N, 2) recovered goals, or None when goals were not learned.
        weight_history: (I+1, B, N, K) weights after each iteration (the initial first).
        goal_history: (I+1, B, N, 2) or None.
        mismatch: (I, B, N, K) relative mismatch (Phi_model - Phi_demo) / Phi_demo at
            each iteration's (last) rollouts.
        feature_names: the K feature names.
        runtime_s: wall-clock seconds.
        converged: fraction of the rollouts' solves that converged.
    """

    weights: Tensor
    goals: Tensor | None
    weight_history: Tensor
    goal_history: Tensor | None
    mismatch: Tensor
    feature_names: tuple[str, ...]
    runtime_s: float
    converged: float


@dataclass
class _Sampler:
    """Model rollouts under given weights; keeps the last closed-loop solution as the next
    solve's warm start (the only state, local to one :func:`mairl` call)."""

    make_game: GameBuilder
    x0: Tensor
    steps: int
    settings: RolloutSettings
    generator: torch.Generator
    warm: Tensor | None = None

    def __call__(self, weights: Tensor, goals: Tensor | None) -> tuple[Game, Tensor, Tensor,
                                                                       Tensor]:
        """(game of B R rollouts, states (B R, L+1, n), controls (B R, L, M), converged)."""
        s = self.settings
        game = self.make_game(weights, goals)
        B, R = self.x0.shape[0], s.rollouts
        rep = torch.arange(B, device=self.x0.device).repeat_interleave(R)
        if s.mode == "closed_loop":
            H = s.horizon or game.horizon
            if self.steps > H:
                raise InvalidValueError(
                    f"closed-loop horizon {H} is shorter than the demonstrations "
                    f"({self.steps} steps)")
            plan = replace(game, horizon=H)
            sol = solve_game(plan, self.x0, s.solver, warm_start=self.warm)
            self.warm = sol.controls
            many = plan.select(rep)
            roll = simulate(many, sol.select(rep), temperature=s.temperature,
                            control_noise=s.control_noise, generator=self.generator)
            states, controls = roll.states[:, : self.steps + 1], roll.controls[:, : self.steps]
            return many, states, controls, sol.converged[rep]
        many = game.select(rep)
        roll = simulate_receding(many, self.x0[rep], steps=self.steps, window=s.window,
                                 settings=s.solver, temperature=s.temperature,
                                 control_noise=s.control_noise, generator=self.generator)
        return many, roll.states, roll.controls, roll.converged


def mairl(
    demos: Demonstrations,
    make_game: GameBuilder,
    initial_weights: Tensor,
    settings: MAIRLSettings | None = None,
    initial_goals: Tensor | None = None,
    callback: Callable[[int, Tensor], None] | None = None,
) -> MAIRLResult:
    """Recover per-agent feature weights (and goals) from demonstrations.

    Args:
        demos: B problems' demonstrations.
        make_game: builds the B games from weights (B, N, K) and goals (B, N, 2) or None;
            their agents' costs must be feature costs (:class:`madg.game.FeatureCost`),
            time-varying parameters indexed from the demonstrations' step 0.
        initial_weights: (B, N, K) or (N, K) starting weights.
        settings: algorithm settings (default the prior work's).
        initial_goals: (B, N, 2) or (N, 2) starting goals when learning them (default the
            demonstrations' mean final positions).
        callback: called as callback(k, weights) after each iteration (progress).
    """
    settings = settings or MAIRLSettings()
    start = time.perf_counter()
    B, D, L = demos.num_problems, demos.num_demos, demos.horizon
    w = initial_weights.to(demos.states).clone()
    if w.ndim == 2:
        w = w.unsqueeze(0).repeat(B, 1, 1)
    probe = make_game(w, None if initial_goals is None else initial_goals.to(w))
    N, K = probe.num_agents, int(w.shape[-1])
    if w.shape[:2] != (B, N):
        raise ShapeError(f"initial_weights must be (B={B}, N={N}, K), got {tuple(w.shape)}")
    for i, agent in enumerate(probe.agents):
        if not hasattr(agent.cost, "feature_values"):
            raise InvalidValueError(f"MA-IRL needs agents with feature costs; agent {i} has "
                            f"{type(agent.cost).__name__}")
    names = tuple(getattr(probe.agents[0].cost, "names", ()))
    learn = torch.tensor([nm not in settings.fixed_features for nm in names], device=w.device)
    if len(names) != K:
        raise ShapeError(f"the game's agents have {len(names)} features, the weights {K}")

    g: Tensor | None = None
    if settings.learn_goals:
        if initial_goals is None:
            g = torch.stack([demos.states[:, :, -1, probe.position_indices(i)].mean(1)
                             for i in range(N)], dim=1)
        else:
            g = initial_goals.to(w).clone()
            if g.ndim == 2:
                g = g.unsqueeze(0).repeat(B, 1, 1)
    elif initial_goals is not None:
        g = initial_goals.to(w)
        if g.ndim == 2:
            g = g.unsqueeze(0).repeat(B, 1, 1)

    demo_rep = torch.arange(B, device=w.device).repeat_interleave(D)
    flat_states = demos.states.reshape(B * D, L + 1, -1)
    flat_controls = demos.controls.reshape(B * D, L, -1)

    def demo_counts() -> FeatureCounts:
        fc = feature_counts(make_game(w, g).select(demo_rep), flat_states, flat_controls,
                            settings.learn_goals)
        return _mean_counts(fc, B, D)

    demo = demo_counts()
    gen = torch.Generator().manual_seed(settings.seed)
    sample = _Sampler(make_game, demos.x0, L, settings.rollout, gen)
    R = settings.rollout.rollouts
    groups = [[i] for i in range(N)] if settings.schedule == "in_turn" else [list(range(N))]
    w_hist, g_hist, mismatch = [w.clone()], [] if g is None else [g.clone()], []
    n_conv = n_all = 0
    last = torch.zeros_like(w)
    for k in range(settings.iterations):
        eta = settings.step_size / (1.0 + settings.decay * k)
        eta_g = settings.goal_step / (1.0 + settings.decay * k)
        for group in groups:
            game, xs, us, conv = sample(w, g)
            n_conv += int(conv.sum())
            n_all += int(conv.numel())
            model = _mean_counts(feature_counts(game, xs, us, settings.learn_goals), B, R)
            if settings.learn_goals:
                demo = demo_counts()  # the goal-distance counts move with the goals
            scale = torch.clamp(demo.counts / settings.feature_scale, min=1e-12)
            rel = (model.counts - demo.counts) / torch.clamp(demo.counts.abs(), min=1e-12)
            last = rel
            for i in group:
                step = eta * (demo.counts[:, i] - model.counts[:, i]) / scale[:, i]
                new = torch.clamp(w[:, i] - step, min=settings.min_weight)
                w[:, i] = torch.where(learn, new, w[:, i])
                if g is not None and settings.learn_goals:
                    assert demo.goal_gradient is not None and model.goal_gradient is not None
                    assert demo.goal_gradient_norm is not None
                    d = demo.goal_gradient[:, i] - model.goal_gradient[:, i]
                    sigma = torch.clamp(demo.goal_gradient_norm[:, i], min=1e-12)
                    g[:, i] = g[:, i] - eta_g * d / sigma.unsqueeze(-1)
        w_hist.append(w.clone())
        if g is not None:
            g_hist.append(g.clone())
        mismatch.append(last)
        if callback is not None:
            callback(k, w)
    return MAIRLResult(
        weights=w,
        goals=g if settings.learn_goals else None,
        weight_history=torch.stack(w_hist),
        goal_history=torch.stack(g_hist) if settings.learn_goals and g_hist else None,
        mismatch=torch.stack(mismatch) if mismatch else w.new_zeros(0, B, N, K),
        feature_names=names,
        runtime_s=time.perf_counter() - start,
        converged=n_conv / n_all if n_all else float("nan"),
    )


def _mean_counts(fc: FeatureCounts, B: int, D: int) -> FeatureCounts:
    """Average S = B D trajectories' counts per problem."""

    def mean(v: Tensor | None) -> Tensor | None:
        return None if v is None else v.reshape(B, D, *v.shape[1:]).mean(1)

    counts = mean(fc.counts)
    assert counts is not None
    return FeatureCounts(counts, mean(fc.goal_gradient), mean(fc.goal_gradient_norm))
