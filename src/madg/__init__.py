"""madg: multi-agent dynamic games for robot navigation.

Batched maximum-entropy (entropic cost equilibrium) LQ and iterative-LQ game solvers
in PyTorch, data sets of boundedly rational multi-agent trajectories, and guided cost
learning of policy, cost, dynamics and private agent embeddings.

Notation (used everywhere): B batch of games, T horizon, N agents, n_i / m_i state and
control size of agent i; joint state x in R^n (n = sum n_i), joint control u in R^M
(M = sum m_i). Trajectory tensors are batch-first.
"""

from madg.game import (
    Agent,
    DoubleIntegrator,
    Dynamics,
    FeatureCost,
    Game,
    QuadraticCost,
    Unicycle,
)
from madg.solve import (
    GameSolution,
    LQGame,
    LQSolution,
    SolverSettings,
    simulate,
    simulate_receding,
    solve_game,
    solve_lq_game,
)

__version__ = "0.1.0"

__all__ = [
    "Agent",
    "DoubleIntegrator",
    "Dynamics",
    "FeatureCost",
    "Game",
    "GameSolution",
    "LQGame",
    "LQSolution",
    "QuadraticCost",
    "SolverSettings",
    "Unicycle",
    "__version__",
    "simulate",
    "simulate_receding",
    "solve_game",
    "solve_lq_game",
]
