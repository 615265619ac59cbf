"""Inverse games with known features: fit private goals and weights from observed prefixes."""

from madg.inverse.fit import (
    GameBuilder,
    InverseResult,
    InverseSettings,
    fit_private_parameters,
    initial_state,
    update_online,
)
from madg.inverse.prior import ParameterPrior, fit_prior, initial_frames

__all__ = [
    "GameBuilder",
    "InverseResult",
    "InverseSettings",
    "fit_private_parameters",
    "ParameterPrior",
    "fit_prior",
    "initial_frames",
    "initial_state",
    "update_online",
]
