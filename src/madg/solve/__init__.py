"""Forward solvers: the LQ game kernel, the iterative-LQ ECE solver, and simulation."""

from madg.solve.ilq import GameSolution, SolverSettings, solve_game, total_costs
from madg.solve.lq import LQGame, LQSolution, solve_lq_game
from madg.solve.simulate import Rollout, simulate, simulate_receding

__all__ = [
    "GameSolution",
    "LQGame",
    "LQSolution",
    "Rollout",
    "SolverSettings",
    "simulate",
    "simulate_receding",
    "solve_game",
    "solve_lq_game",
    "total_costs",
]
