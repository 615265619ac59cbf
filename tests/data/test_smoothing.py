"""Savitzky-Golay smoothing of imported positions (madg.data.smoothing)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from madg.data.convert import import_arrays
from madg.data.smoothing import savitzky_golay
from madg.errors import DataError, InvalidValueError

F64 = torch.float64


def quadratic_paths(E: int = 4, T1: int = 30, N: int = 2, dt: float = 0.1) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    t = (torch.arange(T1, dtype=F64) * dt)[None, :, None, None]
    p0, v0, a = (torch.randn(E, 1, N, 2, generator=g, dtype=F64) for _ in range(3))
    return p0 + v0 * t + 0.5 * a * t**2


@pytest.mark.parametrize("window", [5, 9, 29])
def test_quadratic_motion_is_kept_exactly_to_the_ends(window: int):
    p = quadratic_paths()
    torch.testing.assert_close(savitzky_golay(p, window), p, atol=1e-10, rtol=0.0)
    # Negative control: a cubic term is not (degree 2 fits it by a parabola).
    cubic = p + (torch.arange(30, dtype=F64) * 0.1)[None, :, None, None] ** 3
    assert float((savitzky_golay(cubic, window) - cubic).abs().max()) > 1e-4


def test_white_noise_shrinks_by_the_filters_gain():
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(2000, 40, 1, 2, generator=g, dtype=F64)
    out = savitzky_golay(noise, 9)
    # The centre coefficients of a 9-step quadratic fit: sum of squares 59/231 = 0.2554.
    ratio = float(out[:, 4:-4].pow(2).mean() / noise[:, 4:-4].pow(2).mean())
    assert ratio == pytest.approx(59 / 231, rel=0.03)
    # Along another dimension it is the same filter.
    torch.testing.assert_close(savitzky_golay(noise.transpose(0, 1), 9, dim=0),
                               out.transpose(0, 1))


def test_an_import_smooths_positions_before_the_velocities(tmp_path):
    g = torch.Generator().manual_seed(2)
    p = quadratic_paths(E=6, T1=40)
    noisy = p + 0.02 * torch.randn(p.shape, generator=g, dtype=F64)
    np.savez(tmp_path / "p.npz", positions=noisy.numpy(), dt=0.1)
    truth_v = (p[:, 1:] - p[:, :-1]) / 0.1
    raw = import_arrays(tmp_path / "p.npz")
    smooth = import_arrays(tmp_path / "p.npz", smooth=9)
    err_raw = float((raw.states[:, :-1, :, 2:] - truth_v).pow(2).mean().sqrt())
    err_smooth = float((smooth.states[:, :-1, :, 2:] - truth_v).pow(2).mean().sqrt())
    assert err_smooth < 0.4 * err_raw, (err_smooth, err_raw)
    assert smooth.settings["smooth"] == 9 and raw.settings["smooth"] == 0


def test_bad_windows_and_states_are_refused(tmp_path):
    p = quadratic_paths(T1=6)
    for window in (4, 3, 1):
        with pytest.raises(InvalidValueError, match="odd number of steps >= 5"):
            savitzky_golay(p, window)
    with pytest.raises(InvalidValueError, match="longer than the episodes' 6 steps"):
        savitzky_golay(p, 7)
    np.savez(tmp_path / "s.npz", states=np.zeros((2, 8, 2, 4)), dt=0.1)
    with pytest.raises(DataError, match="has 'states'"):
        import_arrays(tmp_path / "s.npz", smooth=5)
