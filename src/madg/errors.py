"""Errors raised by madg. Each names the problem (shape, value, file) in one line."""


class MadgError(Exception):
    """Base class of madg's own errors: a user-facing, one-line message."""


class InvalidValueError(MadgError, ValueError):
    """A setting or argument has an impossible value (a negative horizon, say)."""


class ShapeError(MadgError, ValueError):
    """A tensor or array has the wrong shape for what it is used as."""


class NonFiniteError(MadgError, ValueError):
    """An input contains NaN or infinity."""


class SolverError(MadgError, RuntimeError):
    """A solve cannot proceed (for example a singular coupled system)."""


class DataError(MadgError, ValueError):
    """A data file or array is missing fields, foreign, truncated or inconsistent."""


class InvalidTypeError(MadgError, TypeError):
    """An argument is of the wrong type (a list where a tensor is needed, say)."""
