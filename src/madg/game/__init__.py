"""Game model: agents, dynamics, costs and their private parameters."""

from madg.game.costs import (
    AccelerationNorm,
    Collision,
    ControlEffort,
    Cost,
    Feature,
    FeatureCost,
    GoalDistance,
    GoalQuadratic,
    InverseDistance,
    QuadraticCost,
    ReferenceTracking,
    Speed,
)
from madg.game.dynamics import (
    DYNAMICS,
    DoubleIntegrator,
    Dynamics,
    LinearDynamics,
    Unicycle,
    dynamics_by_name,
    invert_controls,
)
from madg.game.game import Agent, Game

__all__ = [
    "DYNAMICS",
    "dynamics_by_name",
    "invert_controls",
    "AccelerationNorm",
    "Agent",
    "Collision",
    "ControlEffort",
    "Cost",
    "DoubleIntegrator",
    "Dynamics",
    "Feature",
    "FeatureCost",
    "Game",
    "GoalDistance",
    "GoalQuadratic",
    "InverseDistance",
    "LinearDynamics",
    "QuadraticCost",
    "ReferenceTracking",
    "Speed",
    "Unicycle",
]
