"""Local polynomial smoothing of recorded positions (``madg import --smooth``).

Tracked positions carry measurement noise, and an import of positions derives the
velocities by finite differences, which divide that noise by dt: 2 cm of noise at
dt = 0.1 s is 0.28 m/s of velocity noise, and the controls that explain the states (the
learned game's latent controls) see it again divided by dt. A Savitzky-Golay filter
(Savitzky & Golay 1964) fits a polynomial of degree ``order`` by least squares to each
window of ``window`` steps and keeps its value at the step; the first and last half
windows take the fit of the first and last whole window, evaluated at their own steps.
The fit is exact for polynomial motion of degree <= ``order`` (constant velocity and
constant acceleration for the default 2), so noiseless data of smooth motion changes
little.
"""

from __future__ import annotations

import torch
from torch import Tensor

from madg.errors import InvalidValueError


def savitzky_golay(x: Tensor, window: int, order: int = 2, dim: int = 1) -> Tensor:
    """``x`` smoothed along ``dim`` (its steps) by a Savitzky-Golay filter of odd length
    ``window`` and polynomial degree ``order`` (module docstring)."""
    if window % 2 != 1 or window < order + 2:
        raise InvalidValueError(f"the smoothing window must be an odd number of steps >= "
                                f"{order + 2 + (order % 2 == 0)} (degree {order}), got {window}")
    T = x.shape[dim]
    if window > T:
        raise InvalidValueError(f"the smoothing window of {window} steps is longer than the "
                                f"episodes' {T} steps")
    h = window // 2
    steps = torch.arange(window, dtype=torch.float64)
    V = (steps.unsqueeze(1) - h) ** torch.arange(order + 1, dtype=torch.float64)  # (w, p)
    fit = torch.linalg.pinv(V)  # (p, w): the polynomial's coefficients from a window
    t = torch.arange(T)
    start = (t - h).clamp(0, T - window)  # each step's window
    offset = (t - start - h).to(torch.float64)  # the step, from its window's centre
    weights = (offset.unsqueeze(1) ** torch.arange(order + 1, dtype=torch.float64)) @ fit
    xt = x.movedim(dim, 0)
    w = weights.to(x).reshape(T, window, *([1] * (xt.ndim - 1)))
    out = torch.zeros_like(xt)
    for j in range(window):  # one window position at a time: memory of one x
        out += w[:, j] * xt[start + j]
    return out.movedim(0, dim)


NOISY_ALTERNATION = -0.3
"""Below this lag-1 autocorrelation of the positions' second differences an import
suggests ``--smooth`` (white noise on positions gives -2/3, smooth motion near +1; the
crossing's positions 0.75, with 1 cm of noise -0.44, with 2 cm -0.60)."""


def second_difference_alternation(p: Tensor, dim: int = 1) -> float | None:
    """The lag-1 autocorrelation of the second differences of ``p`` along ``dim`` (each
    series' mean removed, pooled over the rest): a unit-free sign of measurement noise.
    For white noise e on the positions, the second differences e_{t+1} - 2 e_t + e_{t-1}
    have variance 6 s^2 and lag-1 covariance -4 s^2, so -2/3; the accelerations of smooth
    motion change slowly, so near +1. None for fewer than 4 steps or no variation."""
    x = p.movedim(dim, 0).to(torch.float64)
    if x.shape[0] < 4:
        return None
    a = x[2:] - 2 * x[1:-1] + x[:-2]
    raw = float((a * a).sum())
    a = a - a.mean(0, keepdim=True)
    den = float((a * a).sum())
    if not den > 1e-12 * raw:  # constant accelerations (rounding left): no variation
        return None
    return float((a[1:] * a[:-1]).sum()) / den
