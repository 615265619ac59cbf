"""The generation spec: how a data set was made, as a typed record stored with it.

Generation writes a :class:`GenerationSpec` into the data set's settings (key
``"spec"``, see docs/data-format.md); :func:`generation_spec` reads it back. Whatever
needs the data's own game (the oracle, MA-IRL's game builder) asks the scenario for it
(:meth:`madg.data.scenarios.Scenario.game_for`) with this spec, instead of searching
the settings. Files written before the spec existed are parsed once, here
(:func:`legacy_spec`), from what their settings hold.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

from madg.errors import DataError

if TYPE_CHECKING:
    from madg.data.dataset import Dataset

#: Key of the spec in a data set's settings.
SPEC_KEY = "spec"
SPEC_VERSION = 1


@dataclass(frozen=True)
class GenerationSpec:
    """How the episodes of a data set were generated."""

    scenario: str
    """Name of the scenario (a key of madg.data.scenarios.SCENARIOS)."""
    config: Any
    """The scenario's configuration (its config dataclass, overrides applied)."""
    mode: str
    """"full" (one full-horizon solve, closed-loop feedback) or "receding" (a
    ``window``-step game re-solved every step)."""
    window: int | None
    """Steps of the re-solved game in receding mode; None in full mode."""
    sampling: str
    """How agents sampled their controls: "ece", "isotropic" or "mean"."""
    temperature: float | None
    """ECE temperature tau (None: not recorded, the solver's)."""
    control_noise: float | None
    """Standard deviation of isotropic control noise (None: not recorded)."""

    def __post_init__(self) -> None:
        if self.mode not in ("full", "receding"):
            raise DataError(f"generation mode must be 'full' or 'receding', got {self.mode!r}")
        if (self.mode == "receding") != (self.window is not None):
            raise DataError(f"a {self.mode} generation spec cannot have window {self.window}")
        if self.sampling not in ("ece", "isotropic", "mean"):
            raise DataError(f"unknown control sampling {self.sampling!r}")

    @property
    def control_effort(self) -> float:
        """The fixed quadratic control-effort weight of the agents' costs (0 if none)."""
        return float(getattr(self.config, "control_effort", 0.0))

    @property
    def radius(self) -> float:
        """The agents' radius (m)."""
        return float(self.config.radius)

    def noise(self) -> tuple[float | None, float | None]:
        """(control_noise, temperature) of the sampling: isotropic control noise of that
        standard deviation, or (None, tau) for ECE samples at temperature tau."""
        if self.sampling == "mean":
            return 0.0, self.temperature
        if self.sampling == "isotropic":
            noise = 1.0 if self.control_noise is None else self.control_noise
            return noise, self.temperature
        return None, self.temperature

    def as_json(self) -> dict[str, Any]:
        """The spec as stored in a data set's settings (JSON-serialisable)."""
        cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.config).items()}
        return {"version": SPEC_VERSION, "scenario": self.scenario, "config": cfg,
                "mode": self.mode, "window": self.window, "sampling": self.sampling,
                "temperature": self.temperature, "control_noise": self.control_noise}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> GenerationSpec:
        """The spec stored by :meth:`as_json`; DataError for a foreign one."""
        from madg.data.scenarios import get_scenario

        try:
            scenario = get_scenario(str(d["scenario"]))
            return cls(scenario=scenario.name, config=scenario.configure(d["config"]),
                       mode=str(d["mode"]), window=_int_or_none(d["window"]),
                       sampling=str(d["sampling"]), temperature=_float_or_none(d["temperature"]),
                       control_noise=_float_or_none(d["control_noise"]))
        except (KeyError, TypeError) as e:
            raise DataError(f"the data set's generation spec is incomplete: {e}") from None


def generation_spec(data: Dataset) -> GenerationSpec | None:
    """The data set's generation spec: the stored one, else the one its settings
    imply (:func:`legacy_spec`), or None when the data were not made by a known
    scenario (imported data, say)."""
    stored = data.settings.get(SPEC_KEY)
    if isinstance(stored, Mapping):
        return GenerationSpec.from_json(stored)
    return legacy_spec(data)


def legacy_spec(data: Dataset) -> GenerationSpec | None:
    """The spec of a data set written without one, from its settings (the generator's
    ``{"generate": {...}, "scenario": {...}}``, or flat ``{"radius", "window", ...}``
    in hand-made ones), the first of a name found breadth first through the nested
    settings, and the scenario's defaults where nothing is recorded: the one place
    old settings are searched. Such files without a control-effort setting have none;
    receding-horizon data (``maxent-madg``, or any naming a window without a mode)
    re-plan 10 steps unless the settings name a window."""
    from madg.data.scenarios import SCENARIOS

    scenario = SCENARIOS.get(data.scenario)
    if scenario is None:
        return None
    s = data.settings
    names = {f.name for f in fields(scenario.config_type)}
    options = {k: v for k in names if (v := find_setting(s, k)) is not None}
    options.update(horizon=data.horizon, dt=float(data.dt), num_agents=data.num_agents)
    if "control_effort" in names and "control_effort" not in options:
        options["control_effort"] = 0.0
    config = scenario.configure(options)
    mode = find_setting(s, "mode")
    w = find_setting(s, "window", "receding_window")
    w = int(w) if isinstance(w, int) and not isinstance(w, bool) and w > 0 else None
    receding = scenario.mode == "receding"
    if mode == "receding" or (mode != "full" and receding):
        mode, window = "receding", w or 10
    elif mode is None and w is not None:
        mode, window = "receding", w
    else:
        mode, window = "full", None
    sampling = find_setting(s, "sampling")
    if sampling is None:
        sampling = "isotropic" if receding else "ece"
    elif sampling not in ("ece", "isotropic", "mean"):
        sampling = "ece"
    return GenerationSpec(scenario=scenario.name, config=config, mode=mode, window=window,
                          sampling=sampling,
                          temperature=_float_or_none(find_setting(s, "temperature")),
                          control_noise=_float_or_none(find_setting(s, "control_noise")))


def find_setting(settings: Mapping[str, Any], *names: str, default: Any = None) -> Any:
    """The first of ``names`` in a data set's settings, searched breadth first through
    nested dicts (generation settings nest, e.g. {"generate": {...}, "scenario": {...}})."""
    queue = [settings]
    while queue:
        s = queue.pop(0)
        for k in names:
            if k in s:
                return s[k]
        queue += [v for v in s.values() if isinstance(v, Mapping)]
    return default


def _float_or_none(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _int_or_none(v: Any) -> int | None:
    return None if v is None else int(v)
