"""Inverse games with known features: fit private goals and weights from observed prefixes."""

from madg.inverse.fit import (
    GameBuilder,
    InverseResult,
    InverseSettings,
    fit_private_parameters,
    initial_state,
    update_online,
)

__all__ = [
    "GameBuilder",
    "InverseResult",
    "InverseSettings",
    "fit_private_parameters",
    "initial_state",
    "update_online",
]
