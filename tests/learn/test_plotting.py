"""Fig. 4 and Fig. 5 of a training run."""

from __future__ import annotations

from pathlib import Path

import pytest

from madg.errors import DataError
from madg.plotting.learn import LOSS_FIGURE, PREDICTION_FIGURE, plot_losses, plot_run


def test_plot_run_writes_both_figures(trained_run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, _, run_dir = trained_run
    written = plot_run(run_dir, tmp_path / "figs")
    names = sorted(p.name for p in written)
    assert names == sorted([LOSS_FIGURE, PREDICTION_FIGURE])
    for p in written:
        assert p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plotting_bad_input_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no epochs"):
        plot_losses([], tmp_path / "x.png")
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        plot_run(tmp_path)
