"""Data commands: ``madg generate``, ``import``, ``export``, ``info``, ``merge`` and
``plot dataset``.

Every command that writes a file writes it to a temporary name and renames it, refuses an
existing output without ``--overwrite``, and writes its resolved settings beside it as
``<out>.settings.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import tyro

from madg.cli.main import Command
from madg.data.generate import GenerateSettings


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_settings(
    out: Path, command: str, settings: Any, extra: dict[str, Any] | None = None
) -> Path:
    import madg
    from madg.data.io import settings_path, write_json

    doc = {"command": command, "madg_version": madg.__version__,
           "settings": _jsonable(asdict(settings)), **(extra or {})}
    return write_json(settings_path(out), doc, overwrite=True)


def _check_out(out: Path, overwrite: bool, inputs: Any = ()) -> None:
    """Before any work: ``out`` and its ``<out>.settings.json`` can be written."""
    from madg.data.io import check_output, settings_path

    check_output(out, overwrite, inputs=inputs)
    check_output(settings_path(out), overwrite=True, inputs=inputs)


def _print(lines: list[str]) -> None:
    from rich.console import Console

    Console(highlight=False, soft_wrap=True).print("\n".join(lines), markup=False)


# ---- generate --------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class GenerateCommand(GenerateSettings):
    """Generate a data set of episodes simulated from the ECE policies of the solver."""

    out: Path
    """Output file (HDF5); its settings go to <out>.settings.json."""
    overwrite: bool = False
    """Replace an existing output file."""
    quiet: bool = False
    """No progress (a bar on a terminal, a line per stage otherwise) and no summary."""


def run_generate(s: GenerateCommand) -> int:
    """Generate a data set (scenario, ECE sampling, split, statistics) into an HDF5 file."""
    from madg.data.generate import generate, resolve
    from madg.data.io import save
    from madg.data.stats import format_stats
    from madg.progress import Progress

    plan = resolve(s)  # impossible settings fail before any work
    _check_out(s.out, s.overwrite)
    t0 = time.perf_counter()
    head = f"{s.scenario}, {len(plan.episodes)} episodes"
    # A bar on a terminal; otherwise a line per stage and at each tenth of the work.
    with Progress(head, enabled=not s.quiet) as bar:

        def progress(stage: str, done: int, total: int) -> None:
            bar.update(done, total=total, description=f"{head}: {stage}")

        ds = generate(s, progress)
    seconds = time.perf_counter() - t0
    save(ds, s.out, overwrite=s.overwrite)
    _write_settings(s.out, "generate", s, {"resolved": plan.as_json()})
    if not s.quiet:
        sp = ds.stats.get("splits", {})
        _print([
            f"wrote {s.out}: {ds.num_episodes} episodes x {ds.horizon} steps (dt {ds.dt:g} s), "
            f"{_agents(ds.num_agents)}, {plan.mode} mode, in {seconds:.1f} s",
            f"split: {sp.get('train', 0)} train / {sp.get('val', 0)} val / "
            f"{sp.get('test', 0)} test",
            *format_stats(dict(ds.stats)),
        ])
    return 0


# ---- import / export ---------------------------------------------------------------------


@dataclass(frozen=True)
class ImportSettings:
    """Import outside data: the prior work's demo_data layout or generic .npz arrays."""

    source: tyro.conf.Positional[Path]
    """File to import: a demo_data HDF5/JLD2 file or an .npz archive."""
    out: Path
    """Output madg data file (HDF5)."""
    format: Literal["auto", "demo_data", "npz"] = "auto"
    """Input layout (auto: from the file's contents)."""
    dt: float | None = None
    """Time step in seconds (demo_data: default 0.1; npz: default the file's dt)."""
    seed: int = 0
    """Seed of the train/val/test split."""
    split: tuple[float, float, float] | None = None
    """Fractions of train, validation and test episodes (a seeded split by episode); given,
    it replaces a split stored in the file (npz), else the file's split is kept (default
    0.8 0.1 0.1 for a file without one)."""
    prior_weights: bool = True
    """demo_data: store the prior work's true weights as the private parameters."""
    derive_velocity: bool = True
    """npz positions: append finite-difference velocities to the states."""
    radius: float = 0.25
    """Agent radius in meters (for the statistics)."""
    incomplete: Literal["error", "drop"] = "error"
    """npz: episodes with missing (NaN or inf) states or controls, as episodes of
    different lengths padded with NaN: error (one line naming the first gap) or drop
    (import the complete episodes only)."""
    smooth: int = 0
    """npz positions: smooth them with a Savitzky-Golay filter of this many steps (odd,
    a local quadratic) before the velocities are derived, for tracked positions with
    measurement noise (0: none)."""
    overwrite: bool = False
    """Replace an existing output file."""


def run_import(s: ImportSettings) -> int:
    """Import the prior work's demo_data layout or generic .npz arrays into a madg data file."""
    from madg.data.convert import detect_format, import_arrays, import_demo_data
    from madg.data.io import save
    from madg.data.stats import format_stats
    from madg.errors import DataError

    _check_out(s.out, s.overwrite, inputs=[s.source])
    fmt = detect_format(s.source) if s.format == "auto" else s.format
    if fmt == "demo_data":
        ds = import_demo_data(s.source, dt=0.1 if s.dt is None else s.dt, seed=s.seed,
                              split=s.split, prior_weights=s.prior_weights, radius=s.radius)
    elif fmt == "npz":
        ds = import_arrays(s.source, dt=s.dt, seed=s.seed, split=s.split,
                           derive_velocity=s.derive_velocity, radius=s.radius,
                           incomplete=s.incomplete, smooth=s.smooth)
    else:
        raise DataError(f"{s.source}: already a madg data set; nothing to import")
    save(ds, s.out, overwrite=s.overwrite)
    _write_settings(s.out, "import", s, {"format": fmt})
    _print([f"imported {s.source} ({fmt}): {ds.num_episodes} episodes x {ds.horizon} steps, "
            f"{_agents(ds.num_agents)}, state {ds.state_dim}, controls "
            f"{'none' if ds.control_dim is None else ds.control_dim} -> {s.out}",
            *([f"scenario {ds.scenario}: the file's generation settings fit its arrays "
               "(its known game is kept)"] if ds.scenario != "imported" else []),
            *([f"dropped {dropped} episodes with missing (NaN or inf) values "
               "(--incomplete drop)"] if (dropped := _dropped(ds)) else []),
            *_noise_hint(ds, s.smooth),
            *format_stats(dict(ds.stats))])
    return 0


def _noise_hint(ds: Any, smooth: int) -> list[str]:
    """A line where imported positions look noisy and were not smoothed."""
    from madg.data.smoothing import NOISY_ALTERNATION

    rho = ds.settings.get("second_difference_alternation")
    if smooth or not isinstance(rho, float) or rho >= NOISY_ALTERNATION:
        return []
    window = max(5, 2 * round(0.4 / ds.dt) + 1)
    return [f"the positions look noisy: their second differences alternate in sign (lag-1 "
            f"autocorrelation {rho:.2f}; white noise gives -0.67, smooth motion near +1), "
            "so noise dominates the velocities and accelerations derived from them; "
            f"--smooth {window} (about 0.8 s) fits a local quadratic first "
            "(docs/data-format.md)"]


def _agents(n: int) -> str:
    return "1 agent" if n == 1 else f"{n} agents"


def _dropped(ds: Any) -> int:
    """Episodes an npz import left out for missing values (its settings' count)."""
    where = ds.settings.get("imported_from", ds.settings)
    return int(where.get("dropped_incomplete", 0)) if isinstance(where, dict) else 0


@dataclass(frozen=True)
class ExportSettings:
    """Export a madg data file to the prior work's demo_data layout or .npz arrays."""

    source: tyro.conf.Positional[Path]
    """madg data file to export."""
    out: Path
    """Output file."""
    format: Literal["auto", "demo_data", "npz"] = "auto"
    """Output layout (auto: npz for a .npz name, demo_data otherwise)."""
    overwrite: bool = False
    """Replace an existing output file."""


def run_export(s: ExportSettings) -> int:
    """Export a madg data file to the prior work's demo_data layout or generic .npz arrays."""
    from madg.data.convert import export_arrays, export_demo_data
    from madg.data.io import load

    _check_out(s.out, s.overwrite, inputs=[s.source])
    ds = load(s.source)
    fmt = s.format if s.format != "auto" else ("npz" if s.out.suffix == ".npz" else "demo_data")
    if fmt == "npz":
        export_arrays(ds, s.out, overwrite=s.overwrite)
    else:
        export_demo_data(ds, s.out, overwrite=s.overwrite)
    _write_settings(s.out, "export", s, {"format": fmt})
    _print([f"exported {s.source} ({ds.num_episodes} episodes) to {s.out} ({fmt})"])
    return 0


# ---- info / merge ------------------------------------------------------------------------


@dataclass(frozen=True)
class InfoSettings:
    """Print the contents and quality statistics of a madg data file."""

    path: tyro.conf.Positional[Path]
    """madg data file."""
    json: bool = False
    """Print one JSON object instead of text."""


def run_info(s: InfoSettings) -> int:
    """Print a data file's contents (shapes, parameters, settings) and quality statistics."""
    from madg.data.io import file_info, load
    from madg.data.stats import format_stats, quality_stats

    ds = load(s.path)
    meta = file_info(s.path)
    stats = dict(ds.stats) or quality_stats(ds)
    if s.json:
        print(json.dumps({
            **meta, "scenario": ds.scenario, "dynamics": ds.dynamics, "dt": ds.dt, "seed": ds.seed,
            "episodes": ds.num_episodes, "horizon": ds.horizon, "agents": ds.num_agents,
            "state_dim": ds.state_dim, "control_dim": ds.control_dim,
            "params": {k: list(v.shape) for k, v in ds.params.items()},
            "weight_names": list(ds.weight_names),
            "identities": None if ds.agent_ids is None else int(ds.agent_ids.unique().numel()),
            "settings": dict(ds.settings), "stats": stats,
        }, sort_keys=True))
        return 0
    sp = stats.get("splits", {})
    lines = [
        f"{s.path}: madg data set, format version {meta['format_version']}, written by madg "
        f"{meta['madg_version']} ({meta['size_bytes'] / 1e6:.2f} MB)",
        f"scenario {ds.scenario}, dynamics {ds.dynamics}, dt {ds.dt:g} s, seed {ds.seed}",
        f"episodes {ds.num_episodes} ({sp.get('train', 0)} train / {sp.get('val', 0)} val / "
        f"{sp.get('test', 0)} test), {ds.horizon} steps, {_agents(ds.num_agents)}",
        f"states {tuple(ds.states.shape)}, controls "
        f"{'none' if ds.controls is None else tuple(ds.controls.shape)}",
    ]
    for k, v in sorted(ds.params.items()):
        names = f" ({', '.join(ds.weight_names)})" if k == "weights" and ds.weight_names else ""
        lines.append(f"param {k}: {tuple(v.shape)}{names}")
    if ds.agent_ids is not None:
        lines.append(f"agent identities: {int(ds.agent_ids.unique().numel())} distinct "
                     f"(population {ds.settings.get('generate', {}).get('population')})")
    gen = ds.settings.get("generate") if isinstance(ds.settings, dict) else None
    if gen:
        keys = ["mode", "sampling", "temperature", "shard"]
        if gen.get("sampling") == "isotropic":
            keys[2] = "control_noise"
        if gen.get("mode") == "receding":
            keys.insert(1, "window")
        lines.append("generation: " + ", ".join(f"{k} {gen.get(k)}" for k in keys))
    lines += format_stats(stats)
    _print(lines)
    return 0


@dataclass(frozen=True)
class MergeSettings:
    """Join shards of one generation run (made with --shard I/N) into one data file."""

    shards: tyro.conf.Positional[tuple[Path, ...]]
    """The shard files (any order)."""
    out: Path
    """Output madg data file."""
    allow_incomplete: bool = False
    """Accept shards that do not cover every episode of the run."""
    overwrite: bool = False
    """Replace an existing output file."""


def run_merge(s: MergeSettings) -> int:
    """Merge shards of one run; the result equals the data set made in one run."""
    from madg.data.io import load, save
    from madg.data.merge import expected_episodes, merge
    from madg.data.stats import format_stats
    from madg.errors import DataError

    if not s.shards:
        raise DataError("give the shard files to merge")
    _check_out(s.out, s.overwrite, inputs=s.shards)
    ds = merge([load(p) for p in s.shards])
    total = expected_episodes(ds)
    ranges = ds.stats.get("generation", {}).get("episode_ranges", [])
    complete = total is not None and ranges == [[0, total]]
    if not complete and not s.allow_incomplete:
        raise DataError(f"the shards cover episodes {ranges} of the run's {total}; add the "
                        "missing shards or pass --allow-incomplete")
    save(ds, s.out, overwrite=s.overwrite)
    _write_settings(s.out, "merge", s)
    _print([f"merged {len(s.shards)} shards -> {s.out}: {ds.num_episodes} episodes",
            *format_stats(dict(ds.stats))])
    return 0


# ---- plot -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlotDatasetSettings:
    """Draw a data set: Fig. 2 (one episode), Fig. 3 (all episodes) and a GIF."""

    path: tyro.conf.Positional[Path]
    """madg data file."""
    out: Path | None = None
    """Output folder (default: <path without suffix>_figures beside the data)."""
    episode: int = 0
    """Episode (row of the file) drawn in Fig. 2 and the animation."""
    gif: bool = True
    """Also write an animated GIF of the episode."""
    max_episodes: int | None = None
    """Draw at most this many episodes in Fig. 3 (default: all)."""


def run_plot_dataset(s: PlotDatasetSettings) -> int:
    """Draw the paper's Fig. 2 (one episode) and Fig. 3 (all episodes) and an animated GIF."""
    from madg.data.io import load, write_json
    from madg.errors import InvalidValueError, MadgError
    from madg.plotting.data import plot_dataset

    if s.max_episodes is not None and s.max_episodes < 1:
        raise InvalidValueError(f"max_episodes must be >= 1, got {s.max_episodes}")
    ds = load(s.path)
    out = s.out if s.out is not None else s.path.with_name(s.path.stem + "_figures")
    if out.exists() and not out.is_dir():
        raise MadgError(f"output {out} exists and is not a folder")
    if not out.parent.is_dir():
        raise MadgError(f"cannot write {out}: folder {out.parent} does not exist")
    files = plot_dataset(ds, out, episode=s.episode, gif=s.gif, max_episodes=s.max_episodes)
    import madg

    write_json(out / "plot_settings.json", {"command": "plot dataset",
                                            "madg_version": madg.__version__,
                                            "settings": _jsonable(asdict(s))})
    _print([f"wrote {f}" for f in files])
    return 0


COMMANDS = {
    "generate": Command(GenerateCommand, run_generate),
    "import": Command(ImportSettings, run_import),
    "export": Command(ExportSettings, run_export),
    "info": Command(InfoSettings, run_info),
    "merge": Command(MergeSettings, run_merge),
    "plot dataset": Command(PlotDatasetSettings, run_plot_dataset),
}
