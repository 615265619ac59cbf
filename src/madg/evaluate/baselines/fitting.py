"""One entry point that fits the prediction baselines of this package by name, for the
study and the command line: ``fit_baseline(name, data, observed, seed)``.

Every baseline fits on the train split and makes its choices on the validation split
(window, early stopping) at the evaluated k; the test split is never read. Settings
are the defaults of each module (tuned on the crossing data set of generator seed 7,
not the study's seed 0); ``quick`` cuts the epochs for smoke runs.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

from madg.data.dataset import Dataset
from madg.errors import MadgError
from madg.evaluate.protocol import Predictor

#: The baselines :func:`fit_baseline` knows: name -> description.
PREDICTION_BASELINES: dict[str, str] = {
    "cv_least_squares": "constant velocity, least squares over the last m steps "
                        "(m on validation)",
    "ca_least_squares": "constant acceleration, least squares over the last m steps "
                        "(m on validation)",
    "recurrent_bc": "behaviour cloning, GRU over the whole prefix of all agents, "
                    "rollout loss, early-stopped",
    "recurrent_bc_tf": "behaviour cloning as recurrent_bc, teacher forcing only",
    "forecaster": "GRU encoder-decoder with social pooling (deterministic)",
    "forecaster_k5": "the forecaster with 5 winner-takes-all modes (min-ADE_5)",
}

#: Epochs of the learned baselines under ``quick``.
QUICK_EPOCHS = 3


@dataclass(frozen=True)
class FittedBaseline:
    """A fitted baseline.

    Attributes:
        name: its name (a key of :data:`PREDICTION_BASELINES`).
        predictor: the protocol's predictor.
        settings: the resolved settings, JSON-serialisable (write them beside results).
        fit_seconds: wall-clock seconds of the fit.
        samples: K for a method that samples (``predictor.sample``), else 0.
    """

    name: str
    predictor: Predictor
    settings: dict[str, Any]
    fit_seconds: float
    samples: int = 0


def fit_baseline(name: str, data: Dataset, observed: int, seed: int = 0,
                 quick: bool = False, progress: bool = False) -> FittedBaseline:
    """Fit the baseline called ``name`` on ``data`` for predictions after k =
    ``observed`` (seed ``seed`` where it trains). MadgError for an unknown name."""
    from madg.evaluate.baselines.forecaster import ForecasterSettings, train_forecaster
    from madg.evaluate.baselines.least_squares import select_window
    from madg.evaluate.baselines.recurrent_bc import RecurrentBCSettings, train_recurrent_bc

    if name not in PREDICTION_BASELINES:
        raise MadgError(f"unknown baseline {name!r}; choose from "
                        f"{', '.join(PREDICTION_BASELINES)}")
    start = time.perf_counter()
    settings: dict[str, Any]
    predictor: Any
    samples = 0
    if name in ("cv_least_squares", "ca_least_squares"):
        sel = select_window(data, 1 if name == "cv_least_squares" else 2, observed)
        predictor = sel.predictor
        settings = {**dataclasses.asdict(sel.predictor), "split": sel.split,
                    "val_ade": dict(zip([c.name for c in sel.candidates], sel.val_ade,
                                        strict=True))}
    elif name in ("recurrent_bc", "recurrent_bc_tf"):
        extra: dict[str, Any] = {"epochs": QUICK_EPOCHS} if quick else {}
        bc_settings = RecurrentBCSettings(observed=observed, seed=seed,
                                          rollout_weight=0.0 if name.endswith("_tf") else 1.0,
                                          **extra)
        predictor = train_recurrent_bc(data, bc_settings, progress)
        settings = {**dataclasses.asdict(bc_settings), **_history(predictor.history)}
    else:
        extra = {"epochs": QUICK_EPOCHS} if quick else {}
        samples = 5 if name == "forecaster_k5" else 0
        fc_settings = ForecasterSettings(observed=observed, seed=seed,
                                         modes=max(samples, 1), **extra)
        predictor = train_forecaster(data, fc_settings, progress)
        settings = {**dataclasses.asdict(fc_settings), **_history(predictor.history)}
    return FittedBaseline(name=name, predictor=predictor, settings=settings,
                          fit_seconds=time.perf_counter() - start, samples=samples)


def _history(h: Any) -> dict[str, Any]:
    return {"epochs_run": len(h.val_ade), "best_epoch": h.best_epoch,
            "best_val_ade": h.best_val_ade, "train_seconds": h.seconds}
