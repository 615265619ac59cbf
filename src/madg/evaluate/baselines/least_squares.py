"""Constant velocity and constant acceleration fitted by least squares over the last m
observed positions, m chosen on the validation split.

Each agent's last m observed positions p_{k-m+1..k} are fitted, per coordinate, by a
polynomial of degree d in the step offset s = -(m-1)..0 (d = 1: constant velocity,
d = 2: constant acceleration), p(s) = c_0 + c_1 s + c_2 s^2, and the prediction is
p(1..T-k). ``anchored`` fits through the last observed position instead (c_0 = p_k,
least squares on the others), which keeps the prediction continuous at step k. With
m = d + 1 both reduce to finite differences (m = 2, d = 1: the one-step constant
velocity); larger m averages out noise and the start from rest. The fit is one
pseudo-inverse of the (m, d+1) design matrix applied to every episode and agent at once.

The polynomial is exact wherever the positions are: constant-velocity motion for d >= 1
and constant acceleration for d = 2 (forward-Euler double integrators under a constant
control move on exact parabolas in s). The other state entries follow the predicted
positions through the forward differences Δp_s = p(s+1) - p(s), exactly as the built-in
forward-Euler models do: double integrator v_s = Δp_s / dt; unicycle speed |Δp_s| / dt
and heading the angle of Δp_s (unwrapped from the last observed heading); entries of
unknown dynamics are held at their last observed value.

:func:`select_window` picks (m, anchored) by the validation ADE at the evaluation's k,
so nothing is tuned on the test split.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from madg.data.dataset import Dataset
from madg.errors import InvalidValueError, ShapeError
from madg.evaluate.baselines.scene_encoder import complete_states
from madg.evaluate.protocol import EvaluationSettings, PredictionInfo, evaluate_predictor


def polynomial_extrapolation(
    observed: Tensor,
    steps: int,
    dt: float,
    degree: int = 1,
    window: int = 2,
    dynamics: str = "unknown",
    anchored: bool = False,
    position: tuple[int, int] = (0, 1),
) -> Tensor:
    """Predict ``steps`` states (E, steps, N, n) after observed states (E, k+1, N, n) by
    a least-squares polynomial of ``degree`` through the last ``window`` positions.

    The window is clipped to the k+1 observed states, and the degree to window - 1 (so
    k = 1 gives the one-step constant velocity for either degree).
    """
    if observed.ndim != 4 or observed.shape[1] < 2:
        raise ShapeError(
            f"least-squares extrapolation needs observed states (E, k+1 >= 2, N, n), got "
            f"{tuple(observed.shape)}"
        )
    if degree < 0 or window < 2 or steps < 1:
        raise InvalidValueError(f"need degree >= 0, window >= 2, steps >= 1; got {degree}, "
                         f"{window}, {steps}")
    m = min(window, observed.shape[1])
    d = min(degree, m - 1)
    pos = list(position)
    dtype, device = observed.dtype, observed.device
    p = observed[:, -m:][..., pos]  # (E, m, N, 2)
    s = torch.arange(-(m - 1), 1, dtype=dtype, device=device)  # (m,)
    ahead = torch.arange(1, steps + 2, dtype=dtype, device=device)  # one more for Δp
    first = 1 if anchored else 0
    powers = torch.arange(first, d + 1, dtype=dtype, device=device)
    X = s.unsqueeze(-1) ** powers  # (m, d+1-first)
    Xa = ahead.unsqueeze(-1) ** powers  # (steps+1, d+1-first)
    fit = Xa @ torch.linalg.pinv(X)  # (steps+1, m): the linear map data -> prediction
    # Anchored: through p_k, least squares on p(s) - p_k = sum_{j>=1} c_j s^j.
    base = p[:, -1:] if anchored else torch.zeros_like(p[:, -1:])
    future = torch.einsum("am,emnc->eanc", fit, p - base) + base  # (E, steps+1, N, 2)
    # The velocity entries of the state at step k+s are Δp_{k+s} / dt (forward Euler).
    return complete_states(observed[:, -1], future[:, :steps], dt, dynamics,
                           after=future[:, steps:], position=position)


@dataclass(frozen=True)
class LeastSquaresExtrapolation:
    """The least-squares polynomial predictor of the evaluation protocol
    (:func:`polynomial_extrapolation`)."""

    degree: int = 1
    """Polynomial degree d: 1 constant velocity, 2 constant acceleration."""
    window: int = 2
    """m: the last m observed positions are fitted (clipped to k+1)."""
    anchored: bool = False
    """Fit through the last observed position (c_0 = p_k) instead of freely."""

    def __post_init__(self) -> None:
        if self.degree < 0 or self.window < self.degree + 1 or self.window < 2:
            raise InvalidValueError(f"need window >= max(degree + 1, 2), got window {self.window} "
                             f"for degree {self.degree}")

    @property
    def name(self) -> str:
        kind = {1: "constant velocity", 2: "constant acceleration"}.get(
            self.degree, f"degree {self.degree}")
        return f"{kind} (least squares, m={self.window}{', anchored' if self.anchored else ''})"

    def __call__(self, observed: Tensor, info: PredictionInfo) -> Tensor:
        return polynomial_extrapolation(observed, info.steps, info.dt, self.degree,
                                        self.window, info.dynamics, self.anchored)


@dataclass(frozen=True)
class WindowSelection:
    """The outcome of :func:`select_window`.

    Attributes:
        predictor: the candidate with the lowest validation ADE (ties: the smallest m,
            then unanchored).
        candidates: every candidate tried, in order.
        val_ade: (C,) validation ADE of each candidate (m).
        split: the split they were scored on.
        observed: the k they were scored at.
    """

    predictor: LeastSquaresExtrapolation
    candidates: tuple[LeastSquaresExtrapolation, ...]
    val_ade: tuple[float, ...]
    split: str
    observed: int


def default_windows(degree: int, observed: int) -> tuple[int, ...]:
    """The window grid max(d+1, 2)..k+1 (every window the k+1 observed states allow)."""
    return tuple(range(max(degree + 1, 2), observed + 2))


def select_window(
    data: Dataset,
    degree: int,
    observed: int,
    windows: Sequence[int] | None = None,
    anchored: Sequence[bool] = (False, True),
    split: str = "val",
) -> WindowSelection:
    """Pick the window m (and whether to anchor) of a degree-``degree`` least-squares
    extrapolation by its ADE on ``split`` (default the validation split) at k =
    ``observed``; returns every candidate's score."""
    grid = tuple(windows) if windows is not None else default_windows(degree, observed)
    grid = tuple(w for w in grid if w >= max(degree + 1, 2))
    if not grid:
        raise InvalidValueError(f"no window of the grid fits degree {degree} "
                                f"(need >= {degree + 1})")
    candidates = tuple(LeastSquaresExtrapolation(degree, w, a) for w in grid for a in anchored)
    ev = EvaluationSettings(observed=observed, split=split)
    scores = tuple(evaluate_predictor(c, data, ev, c.name).ade for c in candidates)
    best = min(range(len(candidates)), key=lambda i: (scores[i], i))
    return WindowSelection(predictor=candidates[best], candidates=candidates, val_ade=scores,
                           split=split, observed=observed)
