"""The study's results: what each job measured, keyed by a frozen :class:`RunKey`, and
their merge into per-method, per-metric values over seeds."""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class RunKey:
    """What a job of the study computes: one method (and variant) at one seed.

    Attributes:
        method: "madg", "prototype", a baseline's name or "mairl".
        variant: the ablation variant of madg's model (a name in ABLATIONS), or None.
        seed: the seed's index i (the seed itself is the study's seed + i).
        data: the index j of the study's data set (generator seed: the study's seed + j).
        observed: for a job of the curve against k only: the k it fits and evaluates
            at (None: the study's k).
    """

    method: str
    variant: str | None = None
    seed: int = 0
    data: int = 0
    observed: int | None = None

    @property
    def label(self) -> str:
        """The method's name in the report ("ablation:<variant>" for a variant)."""
        return self.method if self.variant is None else f"ablation:{self.variant}"

    @property
    def job_name(self) -> str:
        """The job's name in progress lines and the CPU table: "madg (seed 1)", "forecaster
        (seed 0, data set 1)", "forecaster (seed 0, k = 5)"."""
        parts = [f"seed {self.seed}"]
        if self.data:
            parts.append(f"data set {self.data}")
        if self.observed is not None:
            parts.append(f"k = {self.observed}")
        return f"{self.label} ({', '.join(parts)})"


@dataclass(frozen=True)
class DataKey:
    """A job making an ablation variant's extra data set."""

    variant: str


@dataclass
class Results:
    """Per method, per metric, the values over seeds (filled as the study runs)."""

    values: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    curves: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    stages: dict[str, float] = field(default_factory=dict)
    """Wall-clock seconds of each stage of the study."""
    episodes: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    """Per method, per metric, one list of per-test-episode values per seed (the
    bootstrap's input: :mod:`madg.evaluate.study.intervals`)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Resolved settings of each method's fit (name -> JSON-ready settings)."""
    cpu: dict[str, float] = field(default_factory=dict)
    """CPU seconds of each job (one torch thread), by the job's name."""
    figures: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per method, Fig. 5's data of its first test episodes (seed 0, first data set):
    ``states``, ``predicted`` (E, T + 1, N, n; the observed steps then the prediction),
    ``observed`` and ``split`` (:func:`madg.plotting.learn.plot_predictions`)."""

    def merge(self, other: Results) -> None:
        """Append another job's values, curves, notes and stage times."""
        for method, ms in other.values.items():
            for metric, vals in ms.items():
                self.values.setdefault(method, {}).setdefault(metric, []).extend(vals)
        for method, cs in other.curves.items():
            for name, curves in cs.items():
                self.curves.setdefault(method, {}).setdefault(name, []).extend(curves)
        for method, eps in other.episodes.items():
            for metric, per_seed in eps.items():
                self.episodes.setdefault(method, {}).setdefault(metric, []).extend(per_seed)
        self.notes.extend(other.notes)
        self.stages.update(other.stages)
        self.settings.update(other.settings)
        self.cpu.update(other.cpu)
        self.figures.update(other.figures)

    def add(self, method: str, metric: str, value: float | None) -> None:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return
        self.values.setdefault(method, {}).setdefault(metric, []).append(float(value))

    def add_episodes(self, method: str, metric: str, values: Any) -> None:
        """One seed's per-test-episode values (E,) of ``metric``."""
        self.episodes.setdefault(method, {}).setdefault(metric, []).append(
            [float(v) for v in values])

    def add_curve(self, method: str, name: str, curve: Sequence[float]) -> None:
        self.curves.setdefault(method, {}).setdefault(name, []).append([float(v) for v in curve])

    def summary(self, method: str, metric: str) -> tuple[float, float, int] | None:
        vals = self.values.get(method, {}).get(metric)
        if not vals:
            return None
        sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
        return statistics.fmean(vals), sd, len(vals)

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for method, ms in self.values.items():
            for metric, vals in ms.items():
                s = self.summary(method, metric)
                assert s is not None
                out.append({"method": method, "metric": metric, "mean": s[0], "std": s[1],
                            "seeds": s[2], "values": vals})
        return out

    def record(self, method: str, ev: Any, data: Any = None) -> None:
        """The protocol metrics of an Evaluation, as rows of ``method``; with the
        evaluated ``data`` (test split) also its per-episode values."""
        if data is not None:
            from madg.evaluate.study.intervals import episode_metrics

            for metric, vals in episode_metrics(ev, data).items():
                self.episodes.setdefault(method, {}).setdefault(metric, []).append(vals)
        m = ev.metrics()
        for k in ("ade", "fde", "collision_rate", "goal_reach_rate", "min_distance_w1"):
            self.add(method, k, m.get(k))
        for i, v in enumerate(m.get("ade_per_agent", [])):
            self.add(method, f"ade_agent{i}", v)
        self.add(method, "data_collision_rate", m.get("data_collision_rate"))
        self.add_curve(method, "error_by_horizon", m.get("error_by_horizon", []))
