"""Savitzky-Golay smoothing of imported positions (madg.data.smoothing)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from madg.data.convert import import_arrays
from madg.data.smoothing import savitzky_golay, second_difference_alternation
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


def test_the_alternation_of_second_differences_tells_noise_from_motion():
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(200, 50, 2, 2, generator=g, dtype=F64)
    assert second_difference_alternation(noise) == pytest.approx(-2 / 3, abs=0.02)
    t = torch.arange(50, dtype=F64)[None, :, None, None] * 0.1
    smooth = torch.sin(t * (1 + torch.rand(20, 1, 2, 2, generator=g, dtype=F64)))
    assert second_difference_alternation(smooth) > 0.9
    assert second_difference_alternation(quadratic_paths()) is None  # constant 2nd diff.
    assert second_difference_alternation(noise[:, :3]) is None


def test_a_noisy_import_suggests_smoothing(tmp_path, capsys):
    from madg.cli.main import main

    g = torch.Generator().manual_seed(4)
    t = torch.arange(40, dtype=F64)[None, :, None, None] * 0.05
    p = torch.sin(t * (1 + torch.rand(30, 1, 2, 2, generator=g, dtype=F64)))
    noisy = p + 0.02 * torch.randn(p.shape, generator=g, dtype=F64)
    for name, arr in (("clean", p), ("noisy", noisy)):
        np.savez(tmp_path / f"{name}.npz", positions=arr.numpy(), dt=0.05)
    assert main(["import", str(tmp_path / "clean.npz"), "--out", str(tmp_path / "c.h5")]) == 0
    assert "look noisy" not in capsys.readouterr().out
    assert main(["import", str(tmp_path / "noisy.npz"), "--out", str(tmp_path / "n.h5")]) == 0
    assert "look noisy" in (out := capsys.readouterr().out) and "--smooth 17" in out
    assert main(["import", str(tmp_path / "noisy.npz"), "--out", str(tmp_path / "s.h5"),
                 "--smooth", "17"]) == 0
    assert "look noisy" not in capsys.readouterr().out
