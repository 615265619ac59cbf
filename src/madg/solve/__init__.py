"""Forward solvers: the LQ game kernel, the iterative-LQ ECE solver, and simulation
(module layout in docs/solver.md)."""

from madg.solve.expand import expand_game, linearize_dynamics, quadratize_costs
from madg.solve.ilq import GameSolution, SolverSettings, solve_game, total_costs
from madg.solve.lq import LQGame, LQSolution, solve_lq_game
from madg.solve.regularize import shift_regularize
from madg.solve.simulate import (
    Rollout,
    Sampling,
    policy_rollout,
    receding_horizon,
    simulate,
    simulate_receding,
    solve_retrying,
)

__all__ = [
    "GameSolution",
    "LQGame",
    "LQSolution",
    "Rollout",
    "Sampling",
    "SolverSettings",
    "expand_game",
    "linearize_dynamics",
    "policy_rollout",
    "quadratize_costs",
    "receding_horizon",
    "shift_regularize",
    "simulate",
    "simulate_receding",
    "solve_game",
    "solve_lq_game",
    "solve_retrying",
    "total_costs",
]
