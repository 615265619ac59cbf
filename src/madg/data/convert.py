"""Import and export: the prior work's ``demo_data`` layout and generic ``.npz`` arrays.

``demo_data`` (MaxEnt-MADG, notes Sec. 3): an HDF5 (JLD2) file with one float64 dataset
``demo_data`` of shape (F, T+1, E) = (features, time, demonstrations) as h5py shows it,
F = 10 N for N unicycles: rows 0..4N-1 the joint state (x, y, v, theta per agent),
4N..8N-1 the reference (the zero-control rollout of the initial state), 8N..10N-1 the
controls (a, omega per agent) with the last time column zero.

Generic arrays (``.npz``): ``states`` (E, T+1, N, n) or ``positions`` (E, T+1, N, 2)
(one of the two; a 3-d array is one episode), optional ``controls`` (E, T, N, m),
``dt``, ``agent_ids`` (E, N), ``split`` (E,), ``episode_index`` (E,), private
parameters ``param_<name>`` (E, N, k) (``goal`` and ``weights`` also without the
prefix) and ``weight_names``. State-only demonstrations of any number of agents import;
episodes with missing (NaN or inf) values are refused or left out
(:mod:`madg.data.incomplete`).
Imported data are scenario ``imported``, except a file that ``madg export`` wrote whose
``scenario`` and generation ``settings`` still fit its ``states``: that comes back as its
scenario, with its known game.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor

from madg.data.dataset import MAX_MAGNITUDE, Dataset, check_magnitude
from madg.data.generate import split_assignment, with_stats
from madg.data.incomplete import check_incomplete, complete_episodes
from madg.data.io import HDF5_SIGNATURE, atomic_path, open_hdf5
from madg.data.smoothing import savitzky_golay, second_difference_alternation
from madg.data.stats import zero_control_rollout
from madg.errors import DataError, InvalidValueError
from madg.game.dynamics import DYNAMICS
from madg.game.library import MAXENT_MADG_FEATURES, MAXENT_MADG_WEIGHTS

DEMO_STATE, DEMO_CONTROL = 4, 2
"""The demo_data layout's state and control size per agent (unicycles)."""


DEFAULT_SPLIT = (0.8, 0.1, 0.1)
"""The split of an import that neither gives ``split`` nor finds one in the file."""


def _check_options(split: Sequence[float], radius: float) -> None:
    """InvalidValueError for import options no data set can have (checked whether or
    not the file brings its own split)."""
    if (len(split) != 3 or not all(math.isfinite(f) for f in split) or min(split) < 0
            or abs(sum(split) - 1) > 1e-6):
        raise InvalidValueError(f"split must be three fractions >= 0 that sum to 1, got "
                                f"{tuple(split)}")
    if not 0 < radius < math.inf:
        raise InvalidValueError(f"radius must be > 0 and finite, got {radius}")


def _check_dt(dt: float | None, path: Path) -> None:
    if dt is not None and not 0 < dt < math.inf:
        raise InvalidValueError(f"dt must be a finite number > 0, got {dt}")


def _split(seed: int, episodes: int, fractions: Sequence[float]) -> Tensor:
    _check_options(fractions, 1.0)
    return split_assignment(seed, episodes, fractions)


# ---- demo_data -------------------------------------------------------------------------


def import_demo_data(
    path: Path,
    dt: float = 0.1,
    seed: int = 0,
    split: Sequence[float] | None = None,
    prior_weights: bool = True,
    radius: float = 0.25,
) -> Dataset:
    """Read a ``demo_data`` file (the prior work's data set) into a Dataset of unicycles.

    Args:
        dt: the time step of the demonstrations (the prior work's 0.1 s).
        seed: seed of the train/val/test split.
        prior_weights: store the prior work's true weights ([1, 1, 8 | 0.5, 0.5, 10] for
            two agents; the layout itself carries none) as the private parameters.
        radius: agent radius, for the statistics.
    """
    path = Path(path)
    split = DEFAULT_SPLIT if split is None else split
    _check_options(split, radius)
    _check_dt(dt, path)
    with open_hdf5(path) as f:
        if "demo_data" not in f or not isinstance(f["demo_data"], h5py.Dataset):
            raise DataError(f"{path}: no 'demo_data' dataset (not the prior work's layout)")
        try:
            arr = np.asarray(f["demo_data"][()], dtype=np.float64)
        except OSError:
            raise DataError(f"{path}: 'demo_data' cannot be read (truncated or damaged "
                            "file)") from None
        except (TypeError, ValueError):
            raise DataError(f"{path}: 'demo_data' must be a numeric array") from None
        dyn = f.attrs.get("dynamics", "unicycle")
        dynamics = dyn.decode() if isinstance(dyn, bytes) else str(dyn)
    if arr.ndim != 3:
        raise DataError(f"{path}: demo_data must be (features, time, demos), got shape {arr.shape}")
    F, T1, E = arr.shape
    per_agent = 2 * DEMO_STATE + DEMO_CONTROL
    if F % per_agent or F == 0:
        raise DataError(f"{path}: demo_data has {F} feature rows; the layout needs 10 per agent "
                        "(4 state, 4 reference, 2 control)")
    if T1 < 2:
        raise DataError(f"{path}: demo_data needs at least 2 time steps, got {T1}")
    if E == 0:
        raise DataError(f"{path}: demo_data has no episodes (demonstrations)")
    N = F // per_agent
    x = torch.from_numpy(arr).permute(2, 1, 0)  # (E, T+1, F)
    states = x[:, :, : DEMO_STATE * N].reshape(E, T1, N, DEMO_STATE)
    controls = x[:, :-1, 2 * DEMO_STATE * N :].reshape(E, T1 - 1, N, DEMO_CONTROL)
    params: dict[str, Tensor] = {}
    names: tuple[str, ...] = ()
    if prior_weights and N in MAXENT_MADG_WEIGHTS:
        w = torch.tensor(MAXENT_MADG_WEIGHTS[N], dtype=torch.float64)
        params["weights"] = w.expand(E, N, 3).clone()
        names = MAXENT_MADG_FEATURES
    try:
        ds = Dataset(
            states=states.contiguous(),
            controls=controls.contiguous(),
            params=params,
            split=_split(seed, E, split),
            dt=float(dt),
            dynamics=dynamics,
            scenario="imported",
            settings={"source": str(path), "format": "demo_data", "radius": radius,
                      "seed": seed, "split": list(split), "prior_weights": prior_weights},
            weight_names=names,
            seed=seed,
        )
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    return with_stats(ds)


def export_demo_data(ds: Dataset, path: Path, overwrite: bool = False) -> Path:
    """Write ``ds`` in the ``demo_data`` layout (needs unicycle-sized states (4) and
    controls (2) per agent; the reference rows are the zero-control rollouts)."""
    if ds.controls is None:
        raise DataError("the demo_data layout needs controls; this data set has none")
    if ds.state_dim != DEMO_STATE or ds.control_dim != DEMO_CONTROL:
        raise DataError(f"the demo_data layout needs 4 states and 2 controls per agent, this "
                        f"data set has {ds.state_dim} and {ds.control_dim}")
    if ds.dynamics not in DYNAMICS:
        raise DataError(f"cannot compute the demo_data reference rows for dynamics "
                        f"{ds.dynamics!r} (known: {', '.join(sorted(DYNAMICS))})")
    E, T1, N, _ = ds.states.shape
    ref = zero_control_rollout(ds)
    ctrl = torch.cat([ds.controls, ds.controls.new_zeros(E, 1, N, DEMO_CONTROL)], dim=1)
    rows = torch.cat([ds.states.reshape(E, T1, -1), ref.reshape(E, T1, -1),
                      ctrl.reshape(E, T1, -1)], dim=-1)  # (E, T+1, F)
    arr = np.ascontiguousarray(rows.permute(2, 1, 0).numpy().astype(np.float64))
    with atomic_path(Path(path), overwrite) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("demo_data", data=arr)
        # The layout itself has no dynamics (the prior work's are unicycles): say which,
        # so that importing the file back keeps them.
        f.attrs["dynamics"] = ds.dynamics
    return Path(path)


# ---- generic arrays ----------------------------------------------------------------------


def _raw(z: Any, name: str, path: Path) -> np.ndarray:
    """Array ``name`` of the archive; an object array (which would need pickle) or an
    unreadable member raises DataError."""
    try:
        return np.asarray(z[name])
    except ValueError:
        raise DataError(f"{path}: {name!r} is an object array (pickled); store numbers or "
                        "strings") from None
    except (OSError, EOFError, zipfile.BadZipFile):
        raise DataError(f"{path}: {name!r} cannot be read (truncated or damaged "
                        "archive)") from None


def _array(z: Any, name: str, ndim: int, shape: dict[int, int], path: Path, what: str) -> Tensor:
    a = _raw(z, name, path)
    if a.ndim != ndim or any(a.shape[i] != n for i, n in shape.items()):
        raise DataError(f"{path}: {name!r} must be {what}, got shape {a.shape}")
    if a.dtype.kind not in "fiu":
        raise DataError(f"{path}: {name!r} must be numeric, got dtype {a.dtype}")
    return torch.from_numpy(a.astype(np.float64 if a.dtype.kind == "f" else np.int64))


def import_arrays(
    path: Path,
    dt: float | None = None,
    seed: int = 0,
    split: Sequence[float] | None = None,
    derive_velocity: bool = True,
    radius: float = 0.25,
    incomplete: str = "error",
    smooth: int = 0,
) -> Dataset:
    """Read generic arrays (``.npz``, see the module docstring) into a Dataset.

    Args:
        dt: time step; overrides the file's ``dt`` (one of the two is needed).
        seed: seed of the split (when the file has no ``split``).
        derive_velocity: for ``positions``, append finite-difference velocities
            v_t = (p_{t+1} - p_t) / dt (the last repeated), giving states (x, y, vx, vy).
        radius: agent radius, for the statistics.
        incomplete: episodes with NaN or infinite states or controls: ``"error"`` (one
            line naming the first gap) or ``"drop"`` (left out; the settings count them;
            :mod:`madg.data.incomplete`).
        smooth: for ``positions``, a Savitzky-Golay window (odd, steps) the positions are
            smoothed with before the velocities are derived (0: none;
            :mod:`madg.data.smoothing`).
    """
    path = Path(path)
    _check_options(DEFAULT_SPLIT if split is None else split, radius)
    _check_dt(dt, path)
    check_incomplete(incomplete)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not an .npz archive")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"{path}: not a readable .npz archive ({type(e).__name__})") from None
    if not hasattr(z, "files"):
        raise DataError(f"{path}: not an .npz archive of named arrays")
    with z:
        keys = set(z.files)
        if ("states" in keys) == ("positions" in keys):
            raise DataError(f"{path}: needs exactly one of 'states' (E, T+1, N, n) or 'positions' "
                            f"(E, T+1, N, 2); has {sorted(keys)}")
        name = "states" if "states" in keys else "positions"
        raw = _raw(z, name, path)
        single = raw.ndim == 3
        if raw.ndim not in (3, 4):
            raise DataError(f"{path}: {name!r} must be (E, T+1, N, n) or (T+1, N, n), got shape "
                            f"{raw.shape}")

        def get(k: str, ndim: int, shape: dict[int, int], what: str) -> Tensor:
            # Array k of ndim dims whose sizes `shape` (dim -> size) are checked; a
            # single-episode file has no leading E dim.
            if single:
                sub = {i - 1: n for i, n in shape.items() if i > 0}
                return _array(z, k, ndim - 1, sub, path, what).unsqueeze(0)
            return _array(z, k, ndim, shape, path, what)

        x = get(name, 4, {3: 2} if name == "positions" else {}, "(E, T+1, N, 2)"
                if name == "positions" else "(E, T+1, N, n)").to(torch.float64)
        E, T1, N, _ = x.shape
        if E == 0:
            raise DataError(f"{path}: {name!r} has no episodes (E = 0)")
        if N == 0:
            raise DataError(f"{path}: {name!r} has no agents (N = 0)")
        if T1 < 2:
            raise DataError(f"{path}: {name!r} needs at least 2 time steps, got {T1}")
        if x.shape[-1] < 2:
            raise DataError(f"{path}: {name!r} need at least 2 entries per agent (the x, y "
                            f"position first), got {x.shape[-1]}")
        if dt is None:
            if "dt" not in keys:
                raise DataError(f"{path}: no 'dt' in the file; pass the time step (--dt)")
            dt_arr = _raw(z, "dt", path)
            if dt_arr.size != 1 or dt_arr.dtype.kind not in "fiu":
                raise DataError(f"{path}: 'dt' must be one number, got shape {dt_arr.shape} "
                                f"of dtype {dt_arr.dtype}")
            dt = float(dt_arr.reshape(-1)[0])
        if not 0 < dt < math.inf:
            raise DataError(f"{path}: dt must be a finite number > 0, got {dt}")
        controls = None
        if "controls" in keys:
            controls = get("controls", 4, {0: E, 1: T1 - 1, 2: N},
                           f"(E={E}, T={T1 - 1}, N={N}, m)").to(torch.float64)
            if controls.shape[-1] == 0:
                raise DataError(f"{path}: 'controls' have no entries per agent (m = 0); "
                                "leave 'controls' out for state-only data")
        keep = complete_episodes(path, name, x, controls, incomplete)
        if keep is not None:  # --incomplete drop: the complete episodes only
            x = x[keep]
            controls = None if controls is None else controls[keep]
        try:
            check_magnitude(x, repr(name))
        except DataError as e:
            raise DataError(f"{path}: {e}") from None
        alternation = (second_difference_alternation(x[..., :2], dim=1)
                       if name == "positions" else None)
        if smooth:
            if name != "positions":
                raise DataError(f"{path}: --smooth smooths 'positions' (velocities derived "
                                "after); this file has 'states'")
            try:
                x = savitzky_golay(x, smooth, dim=1)
            except InvalidValueError as e:
                raise InvalidValueError(f"{path}: {e}") from None
        if name == "positions" and derive_velocity:
            v = (x[:, 1:] - x[:, :-1]) / dt
            if not bool(torch.isfinite(v).all()) or float(v.abs().max()) > MAX_MAGNITUDE:
                raise DataError(f"{path}: the velocities derived from 'positions' with dt "
                                f"{dt:g} s overflow or exceed {MAX_MAGNITUDE:g} in "
                                "magnitude; check dt (seconds) and the positions' units")
            x = torch.cat([x, torch.cat([v, v[:, -1:]], dim=1)], dim=-1)
        params: dict[str, Tensor] = {}
        for k in sorted(keys):
            pname = k[len("param_"):] if k.startswith("param_") else None
            pname = k if k in ("goal", "weights") else pname
            if pname:
                params[pname] = get(k, 3, {0: E, 1: N}, f"(E={E}, N={N}, k)").to(torch.float64)
        agent_ids = _integers(get("agent_ids", 2, {0: E, 1: N}, f"(E={E}, N={N})"),
                              "agent_ids", path) if "agent_ids" in keys else None
        episode_index = None
        if "episode_index" in keys:
            episode_index = _integers(get("episode_index", 1, {0: E}, f"(E={E},)"),
                                      "episode_index", path)
        if keep is not None:  # the per-episode arrays of the episodes kept
            params = {k: v[keep] for k, v in params.items()}
            agent_ids = None if agent_ids is None else agent_ids[keep]
            episode_index = None if episode_index is None else episode_index[keep]
        kept = int(x.shape[0])
        if split is not None:  # an explicit split wins over the file's
            sp = _split(seed, kept, split)
        elif "split" in keys:
            sp = _integers(get("split", 1, {0: E}, f"(E={E},)"), "split", path)
            if sp.numel() and (int(sp.min()) < 0 or int(sp.max()) > 2):
                raise DataError(f"{path}: 'split' values must be 0 (train), 1 (val) or 2 "
                                "(test)")
            sp = sp if keep is None else sp[keep]
        else:
            sp = _split(seed, kept, DEFAULT_SPLIT)
        names = tuple(str(s) for s in _raw(z, "weight_names", path).reshape(-1)) \
            if "weight_names" in keys else ()
        meta = {k: _scalar_str(z, k, path)
                for k in ("scenario", "dynamics", "settings") if k in keys}
    settings: dict[str, Any] = {"source": str(path), "format": "npz", "radius": radius,
                                "seed": seed,
                                "split": "from the file" if split is None else list(split),
                                "derive_velocity": derive_velocity,
                                "incomplete": incomplete, "dropped_incomplete": E - kept,
                                "smooth": smooth,
                                "second_difference_alternation": alternation}
    if "settings" in meta:
        try:
            settings["original_settings"] = json.loads(meta["settings"])
        except json.JSONDecodeError:
            settings["original_settings"] = meta["settings"]
    try:
        ds = Dataset(
            states=x.contiguous(),
            controls=controls,
            params=params,
            split=sp,
            dt=float(dt),
            dynamics=meta.get("dynamics", "unknown"),
            scenario="imported",
            settings=settings,
            agent_ids=agent_ids,
            weight_names=names if "weights" in params else (),
            seed=seed,
            episode_index=episode_index,
        )
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    _check_dynamics(ds, path)
    if name == "positions":  # derived velocities are not the scenario's states
        return with_stats(ds)
    return with_stats(_restored_scenario(ds, meta.get("scenario"),
                                         settings.get("original_settings"), settings))


def _restored_scenario(ds: Dataset, name: str | None, original: Any,
                       record: dict[str, Any]) -> Dataset:
    """The data set as the scenario ``name`` that an exported file names, where the
    file's generation settings still describe its states (agents, steps, dt, dynamics,
    state size, and the costs of a game built from them for one episode), so that an
    export read back keeps its known game (``madg infer``, the oracle); else ``ds``
    ('imported')."""
    from dataclasses import replace

    from madg.data.scenarios import SCENARIOS, data_game
    from madg.data.spec import generation_spec
    from madg.solve.ilq import total_costs  # the costs take these parameters

    if name not in SCENARIOS or not isinstance(original, dict) or "weights" not in ds.params:
        return ds
    back = {**original, "imported_from": {k: record[k] for k in (
        "source", "format", "split", "dropped_incomplete")}}
    cand = replace(ds, scenario=name, settings=back)
    try:
        spec = generation_spec(cand)
        if spec is None or spec.scenario != name:
            return ds
        cfg = spec.config
        if (getattr(cfg, "num_agents", ds.num_agents), getattr(cfg, "horizon", ds.horizon)) \
                != (ds.num_agents, ds.horizon) or not math.isclose(
                    float(getattr(cfg, "dt", ds.dt)), ds.dt, rel_tol=1e-9):
            return ds
        game = data_game(cand, torch.zeros(1, dtype=torch.long))
        m = ds.control_dim
        if game.state_dim != ds.num_agents * ds.state_dim or (
                m is not None and game.control_dim != ds.num_agents * m):
            return ds
        x = ds.states[:1].reshape(1, ds.horizon + 1, -1)
        costs = total_costs(game, x, x.new_zeros(1, ds.horizon, game.control_dim))
        if costs.shape != (1, ds.num_agents) or not bool(torch.isfinite(costs).all()):
            return ds
    except (DataError, InvalidValueError, KeyError, TypeError, ValueError, IndexError,
            RuntimeError):
        return ds  # the settings no longer fit these arrays: an imported data set
    return cand


def _check_dynamics(ds: Dataset, path: Path) -> None:
    """A built-in dynamics name must fit the state and control sizes (its model would
    otherwise index past the states: nonsense statistics, then tracebacks in training)."""
    cls = DYNAMICS.get(ds.dynamics)
    if cls is None:
        return
    if ds.state_dim != cls.state_dim:
        raise DataError(f"{path}: dynamics {ds.dynamics!r} have {cls.state_dim} states per "
                        f"agent, the states have {ds.state_dim}; name other dynamics or "
                        "'unknown'")
    if ds.control_dim is not None and ds.control_dim != cls.control_dim:
        raise DataError(f"{path}: dynamics {ds.dynamics!r} have {cls.control_dim} controls "
                        f"per agent, the controls have {ds.control_dim}")


def _integers(t: Tensor, name: str, path: Path) -> Tensor:
    """``t`` as int64; floats that are not whole numbers (0.2, 0.7, which a cast would
    truncate to duplicates) raise DataError."""
    if t.is_floating_point() and not (bool(torch.isfinite(t).all())
                                      and bool((t == t.round()).all())):
        raise DataError(f"{path}: {name!r} must hold integers, got non-integer values")
    return t.long()


def _scalar_str(z: Any, k: str, path: Path) -> str:
    a = _raw(z, k, path)
    if a.size == 0:
        return ""
    return str(a.reshape(-1)[0])


def export_arrays(ds: Dataset, path: Path, overwrite: bool = False) -> Path:
    """Write ``ds`` as generic arrays (``.npz``) that :func:`import_arrays` reads back."""
    arrays: dict[str, np.ndarray] = {
        "states": ds.states.numpy(),
        "split": ds.split.numpy(),
        "dt": np.asarray(ds.dt),
        "scenario": np.asarray(ds.scenario),
        "dynamics": np.asarray(ds.dynamics),
        "settings": np.asarray(json.dumps(dict(ds.settings), sort_keys=True)),
    }
    if ds.controls is not None:
        arrays["controls"] = ds.controls.numpy()
    for k, v in ds.params.items():
        arrays[f"param_{k}"] = v.numpy()
    if ds.weight_names:
        arrays["weight_names"] = np.asarray(ds.weight_names)
    if ds.agent_ids is not None:
        arrays["agent_ids"] = ds.agent_ids.numpy()
    if ds.episode_index is not None:
        arrays["episode_index"] = ds.episode_index.numpy()
    path = Path(path)
    with atomic_path(path, overwrite) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return path


def detect_format(path: Path) -> str:
    """``"npz"``, ``"demo_data"`` or ``"madg"`` from a file's contents."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if not path.is_file():
        raise DataError(f"{path}: is a directory or not a regular file; give a data file")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head[:4] == b"PK\x03\x04":
        return "npz"
    if head != HDF5_SIGNATURE:
        raise DataError(f"{path}: neither an HDF5 file (demo_data or madg data set) nor an "
                        ".npz archive")
    with open_hdf5(path) as f:
        if "demo_data" in f:
            return "demo_data"
        if f.attrs.get("format") is not None:
            return "madg"
    raise DataError(f"{path}: neither a demo_data file, a madg data set nor an .npz archive")
