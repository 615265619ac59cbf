"""The oracle: the ECE solver with the data's true costs and private parameters.

From the observed state of step k it re-plans the rest of the episode with the game that
generated the data and returns the mean (noise-free) trajectory. Its error is the noise
floor of the protocol: what remains is the agents' bounded rationality (ECE sampling or
control noise), which no predictor of the mean can remove.

Two ways to continue, matching how the data were generated:

* ``"resolve"``: solve the (T-k)-step game from x_k over the episode's remaining steps
  and take its nominal trajectory (a feedback Nash / ECE mean is time consistent, so
  this is the generating policy's mean from x_k up to the iterative-LQ approximation);
* ``"receding"``: re-solve a ``window``-step game at every step from the current state
  and apply its mean first control (MaxEnt-MADG's data: 10-step windows).

The game of a data set (:func:`madg.data.scenarios.data_game`) comes from the scenario
that generated it (:meth:`madg.data.scenarios.Scenario.game_for`), through the
generation spec stored with the data (:mod:`madg.data.spec`) and its ``params``:
``maxent-madg`` gives :func:`madg.game.library.maxent_madg_game` (reference: the
zero-control rollout from each episode's initial state), ``crossing`` and ``circle``
:func:`madg.game.library.navigation_game`. The same builder takes estimated weights and
goals in place of the true ones, which is how MA-IRL predicts
(:mod:`madg.evaluate.baselines.mairl`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.data.scenarios import data_game
from madg.errors import DataError, InvalidValueError
from madg.evaluate.protocol import PredictionInfo
from madg.game.game import Game
from madg.game.library import maxent_madg_game
from madg.solve.ilq import SolverSettings, solve_game
from madg.solve.simulate import simulate_receding, window_game


def receding_window(data: Dataset) -> int | None:
    """The re-planning window of receding-horizon data, None for full-horizon data (and
    data of no known scenario), from the data's generation spec (:mod:`madg.data.spec`)."""
    spec = data.generation
    return None if spec is None else spec.window


def generation_noise(data: Dataset) -> tuple[float | None, float | None]:
    """(control_noise, temperature) of the data's sampling: isotropic control noise of
    that standard deviation, or (None, tau) for ECE samples at temperature tau (None: the
    solver's); see :meth:`madg.data.spec.GenerationSpec.noise`."""
    spec = data.generation
    return (None, None) if spec is None else spec.noise()


def joint_states(states: Tensor) -> Tensor:
    """(..., N, n) per-agent states to (..., N n) joint states."""
    return states.reshape(*states.shape[:-2], -1)


def straight_reference(x0: Tensor, steps: int, dt: float) -> Tensor:
    """MaxEnt-MADG's reference (B, steps + 1, 4N): the zero-control unicycle rollout from
    joint states x0 (B, 4N) (straight lines at constant speed)."""
    ones = x0.new_ones(x0.shape[0], x0.shape[-1] // 4, 3)  # weights do not matter here
    game = maxent_madg_game(x0, ones, horizon=steps, dt=dt)
    return torch.cat([p["reference"] for p in game.params], dim=-1)


def control_effort(data: Dataset) -> float:
    """The fixed control-effort weight of a data set's costs (0 if none or unknown)."""
    spec = data.generation
    return 0.0 if spec is None else spec.control_effort


def continue_game(
    game: Game,
    state: Tensor,
    start: int,
    steps: int,
    window: int | None = None,
    settings: SolverSettings | None = None,
    retries: int = 2,
) -> Tensor:
    """Mean joint states (B, steps, n) of steps start+1 .. start+steps of ``game``
    (time-varying parameters indexed from its step 0) continued from joint ``state``
    (B, n) at step ``start``: a ``window``-step receding-horizon re-plan, or (window
    None) one solve of the remaining ``steps``-step game.

    A full solve that does not converge is retried up to ``retries`` times from its last
    iterate with twice the iterations (as the data generator retries); a game that
    never converges keeps its last iterate.
    """
    settings = settings or SolverSettings()
    if window is None:
        sub = window_game(game, start, steps)
        sol = solve_game(sub, state, settings)
        states, controls, ok = sol.states, sol.controls, sol.converged
        for r in range(retries):
            bad = torch.nonzero(~ok).flatten()
            if bad.numel() == 0:
                break
            more = replace(settings, max_iterations=settings.max_iterations * 2 ** (r + 1))
            again = solve_game(sub.select(bad), state[bad], more, warm_start=controls[bad])
            states, controls, ok = states.clone(), controls.clone(), ok.clone()
            states[bad], controls[bad], ok[bad] = again.states, again.controls, again.converged
        return states[:, 1:]
    sub = window_game(game, start, steps + window)
    roll = simulate_receding(sub, state, steps=steps, window=window, settings=settings,
                             control_noise=0.0)
    return roll.states[:, 1:]


@dataclass(frozen=True)
class OracleSettings:
    """Settings of the :class:`Oracle`."""

    mode: str = "auto"
    """"resolve" (solve the remaining game), "receding" (re-plan every step) or "auto"
    (receding for receding-horizon data, else resolve)."""
    window: int | None = None
    """Receding window in steps; None: the data set's (10 for maxent-madg)."""
    solver: SolverSettings = field(default_factory=SolverSettings)
    """Solver settings of every re-plan."""
    retries: int = 2
    """Retries of full re-plans that did not converge (from the last iterate, twice the
    iterations each time)."""

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "resolve", "receding"):
            raise InvalidValueError(
                f"unknown oracle mode {self.mode!r}; choose auto, resolve or receding")


@dataclass(frozen=True, eq=False)
class Oracle:
    """The true-cost predictor of the protocol, for the episodes of ``data`` (the Dataset
    given to :func:`madg.evaluate.protocol.evaluate_predictor`)."""

    data: Dataset
    settings: OracleSettings = field(default_factory=OracleSettings)

    def window(self) -> int | None:
        s = self.settings
        if s.mode == "resolve":
            return None
        w = s.window or receding_window(self.data)
        if s.mode == "receding":
            return w or 10
        return w

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        k = info.observed
        truth = self.data.states[info.episodes, : k + 1]
        if truth.shape != observed.shape or not torch.allclose(truth, observed.to(truth)):
            raise DataError("the oracle was built from another data set than the one observed")
        game = data_game(self.data, info.episodes)
        x = continue_game(game, joint_states(observed[:, -1]), k, info.steps, self.window(),
                          self.settings.solver, self.settings.retries)
        return x.reshape(*x.shape[:2], *observed.shape[2:])
