"""The madg data file: HDF5 via h5py (layout and version in ``docs/data-format.md``).

Root attributes: ``format`` = "madg-dataset", ``format_version``, ``madg_version``,
``scenario``, ``dynamics``, ``dt``, ``seed`` (absent if none), ``weight_names``,
``settings`` and ``stats`` (JSON strings). Datasets: ``states`` (E, T+1, N, n),
``controls`` (E, T, N, m) (absent for state-only data), ``split`` (E,), ``params/<name>``
(E, N, k), ``agent_ids`` (E, N) and ``episode_index`` (E,) when present.

Files are written to a temporary file in the target folder and renamed into place, so an
interrupted write never leaves a file that looks complete; the same data set always gives
the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

import madg
from madg.data.dataset import Dataset
from madg.errors import DataError, MadgError

FORMAT = "madg-dataset"
FORMAT_VERSION = 1
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


# ---- output paths ---------------------------------------------------------------------


def check_output(path: Path, overwrite: bool = False, inputs: Sequence[Path] = ()) -> Path:
    """Check before any work that ``path`` can be written: refuses an existing file
    without ``overwrite`` (FileExistsError), anything there that is not a regular file
    (a device, a FIFO, a socket: even with ``overwrite``, which would replace it), one of
    the command's ``inputs``, and a missing or unwritable folder."""
    path = Path(path)
    if path.is_dir():
        raise MadgError(f"output {path} is a directory; give a file name")
    if os.path.lexists(path):
        # A link is judged by what it points to (the rename replaces only the link).
        mode = (path.stat() if path.exists() else path.lstat()).st_mode
        if not stat.S_ISREG(mode):
            raise MadgError(f"output {path} exists and is not a regular file; refusing to "
                            "replace it")
        for i in inputs:
            if Path(i).exists() and os.path.samefile(i, path):
                raise MadgError(f"output {path} is also an input of the command; write to "
                                "another file")
        if not overwrite:
            raise FileExistsError(f"output {path} exists; pass --overwrite to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise MadgError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MadgError(f"cannot write {path}: folder {parent} is not writable")
    return path


@contextlib.contextmanager
def atomic_path(path: Path, overwrite: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block
    ends normally, removed otherwise."""
    path = check_output(Path(path), overwrite)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if os.path.lexists(path):  # appeared while we worked
            check_output(path, overwrite)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: Path, text: str, overwrite: bool = True) -> Path:
    """Write a text file atomically (temporary file, then rename)."""
    with atomic_path(path, overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: Path, obj: Any, overwrite: bool = True) -> Path:
    """Write ``obj`` as indented, key-sorted JSON, atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n", overwrite)


def settings_path(out: Path) -> Path:
    """Where a command writes the resolved settings of ``out``: ``<out>.settings.json``."""
    out = Path(out)
    return out.with_name(out.name + ".settings.json")


# ---- save ------------------------------------------------------------------------------


def _np(t: torch.Tensor, dtype: Any) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(dtype))


def save(ds: Dataset, path: Path, overwrite: bool = False) -> Path:
    """Write ``ds`` to ``path`` (HDF5), atomically; refuses an existing file without
    ``overwrite``."""
    path = Path(path)
    with atomic_path(path, overwrite) as tmp:
        _write(ds, tmp)
    return path


def _write(ds: Dataset, path: Path) -> None:
    with h5py.File(path, "w", track_order=True) as f:
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["madg_version"] = madg.__version__
        a["scenario"] = ds.scenario
        a["dynamics"] = ds.dynamics
        a["dt"] = float(ds.dt)
        if ds.seed is not None:
            a["seed"] = int(ds.seed)
        a["weight_names"] = json.dumps(list(ds.weight_names))
        a["settings"] = json.dumps(dict(ds.settings), sort_keys=True)
        a["stats"] = json.dumps(dict(ds.stats), sort_keys=True)
        f.create_dataset("states", data=_np(ds.states, np.float64))
        if ds.controls is not None:
            f.create_dataset("controls", data=_np(ds.controls, np.float64))
        f.create_dataset("split", data=_np(ds.split, np.int8))
        g = f.create_group("params", track_order=True)
        for k in sorted(ds.params):
            g.create_dataset(k, data=_np(ds.params[k], np.float64))
        if ds.agent_ids is not None:
            f.create_dataset("agent_ids", data=_np(ds.agent_ids, np.int64))
        if ds.episode_index is not None:
            f.create_dataset("episode_index", data=_np(ds.episode_index, np.int64))


# ---- load ------------------------------------------------------------------------------


def _signature(path: Path) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(8)


def open_hdf5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading; a missing, foreign or damaged file raises
    DataError naming the problem."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a data file")
    if _signature(path) != HDF5_SIGNATURE:
        raise DataError(f"{path}: not an HDF5 file (no HDF5 signature)")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        reason = "truncated" if "truncated" in str(e) else "damaged"
        raise DataError(f"{path}: {reason} HDF5 file, cannot be opened") from None


def _read(f: h5py.File, name: str, path: Path, ndim: int) -> torch.Tensor:
    if name not in f:
        raise DataError(f"{path}: missing dataset {name!r}")
    obj = f[name]
    if not isinstance(obj, h5py.Dataset) or obj.ndim != ndim:
        raise DataError(f"{path}: {name!r} must be a {ndim}-d array, got "
                        f"{getattr(obj, 'shape', type(obj).__name__)}")
    try:
        arr = obj[()]
    except OSError:
        raise DataError(f"{path}: dataset {name!r} cannot be read (truncated or damaged "
                        "file)") from None
    return torch.from_numpy(np.asarray(arr))


def _json_attr(f: h5py.File, name: str, path: Path, default: Any) -> Any:
    if name not in f.attrs:
        return default
    try:
        return json.loads(_str(f.attrs[name]))
    except json.JSONDecodeError:
        raise DataError(f"{path}: attribute {name!r} is not valid JSON") from None


def _str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def load(path: Path) -> Dataset:
    """Read and validate a madg data file (shapes checked against each other)."""
    path = Path(path)
    with open_hdf5(path) as f:
        fmt = f.attrs.get("format")
        if fmt is None or _str(fmt) != FORMAT:
            if "demo_data" in f:
                raise DataError(f"{path}: this is the prior work's demo_data layout, not a madg "
                                "data set; convert it with `madg import`")
            raise DataError(f"{path}: not a madg data set (HDF5 without format={FORMAT!r})")
        version = int(f.attrs.get("format_version", 0))
        if version < 1 or version > FORMAT_VERSION:
            raise DataError(f"{path}: format version {version} is not supported (this madg "
                            f"reads version {FORMAT_VERSION})")
        states = _read(f, "states", path, 4).to(torch.float64)
        controls = _read(f, "controls", path, 4).to(torch.float64) if "controls" in f else None
        split = _read(f, "split", path, 1).to(torch.int64)
        params = {}
        if "params" in f:
            for k in f["params"]:
                params[k] = _read(f, f"params/{k}", path, 3).to(torch.float64)
        agent_ids = _read(f, "agent_ids", path, 2).to(torch.int64) if "agent_ids" in f else None
        index = _read(f, "episode_index", path, 1).to(torch.int64) if "episode_index" in f else None
        seed = int(f.attrs["seed"]) if "seed" in f.attrs else None
        try:
            return Dataset(
                states=states,
                controls=controls,
                params=params,
                split=split,
                dt=float(f.attrs.get("dt", 0.0)),
                dynamics=_str(f.attrs.get("dynamics", "unknown")),
                scenario=_str(f.attrs.get("scenario", "unknown")),
                settings=_json_attr(f, "settings", path, {}),
                agent_ids=agent_ids,
                weight_names=tuple(_json_attr(f, "weight_names", path, [])),
                seed=seed,
                stats=_json_attr(f, "stats", path, {}),
                episode_index=index,
            )
        except DataError as e:
            raise DataError(f"{path}: {e}") from None


load_dataset = load
"""Alias of :func:`load` (the name the learning commands use)."""


def file_info(path: Path) -> dict[str, Any]:
    """The file-level facts of a madg data file: format version and madg version."""
    with open_hdf5(Path(path)) as f:
        return {
            "format_version": int(f.attrs.get("format_version", 0)),
            "madg_version": _str(f.attrs.get("madg_version", "unknown")),
            "size_bytes": Path(path).stat().st_size,
        }

