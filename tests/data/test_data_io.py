"""The HDF5 file: round trips, validation on load, and the errors for foreign, truncated
and inconsistent files, existing outputs and unwritable paths."""

from __future__ import annotations

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

import madg
from madg.data import Dataset, load, save
from madg.data import io as dio
from madg.data.io import FORMAT_VERSION, settings_path
from madg.errors import DataError, MadgError


def _toy(E: int = 3, T: int = 4, N: int = 2, controls: bool = True, ids: bool = True) -> Dataset:
    g = torch.Generator().manual_seed(0)
    return Dataset(
        states=torch.randn(E, T + 1, N, 4, generator=g, dtype=torch.float64),
        controls=torch.randn(E, T, N, 2, generator=g, dtype=torch.float64) if controls else None,
        params={"goal": torch.randn(E, N, 2, generator=g, dtype=torch.float64),
                "weights": torch.rand(E, N, 3, generator=g, dtype=torch.float64)},
        split=torch.tensor([0, 1, 2][:E] + [0] * max(0, E - 3)),
        dt=0.1,
        dynamics="double_integrator",
        scenario="toy",
        settings={"a": [1, 2], "b": {"c": None}},
        agent_ids=torch.arange(E * N).reshape(E, N) if ids else None,
        weight_names=("w1", "w2", "w3"),
        seed=7,
        stats={"collision_rate": 0.25},
        episode_index=torch.arange(E) + 10,
    )


def _assert_equal(a: Dataset, b: Dataset) -> None:
    assert torch.equal(a.states, b.states)
    assert (a.controls is None) == (b.controls is None)
    if a.controls is not None:
        assert torch.equal(a.controls, b.controls)
    assert a.params.keys() == b.params.keys()
    assert all(torch.equal(a.params[k], b.params[k]) for k in a.params)
    assert torch.equal(a.split, b.split)
    assert (a.dt, a.dynamics, a.scenario, a.seed, a.weight_names) == (
        b.dt, b.dynamics, b.scenario, b.seed, b.weight_names)
    assert dict(a.settings) == dict(b.settings) and dict(a.stats) == dict(b.stats)
    for x, y in ((a.agent_ids, b.agent_ids), (a.episode_index, b.episode_index)):
        assert (x is None) == (y is None)
        if x is not None:
            assert torch.equal(x, y)


def test_round_trip_keeps_every_field(tmp_path):
    for ds in (_toy(), _toy(controls=False, ids=False)):
        p = save(ds, tmp_path / "d.h5", overwrite=True)
        _assert_equal(load(p), ds)
    with h5py.File(tmp_path / "d.h5") as f:
        assert f.attrs["format"] == "madg-dataset"
        assert int(f.attrs["format_version"]) == FORMAT_VERSION
        assert f.attrs["madg_version"] == madg.__version__
        assert "controls" not in f


def test_generated_data_round_trips(small_crossing, tmp_path):
    p = save(small_crossing, tmp_path / "g.h5")
    back = load(p)
    _assert_equal(back, small_crossing)
    assert back.settings["generate"]["seed"] == 3
    assert back.settings["scenario"]["radius"] == 0.25
    assert json.loads(json.dumps(dict(back.stats))) == dict(back.stats)


def test_existing_output_is_refused_without_overwrite(tmp_path):
    p = save(_toy(), tmp_path / "d.h5")
    with pytest.raises(FileExistsError, match="--overwrite"):
        save(_toy(), p)
    save(replace(_toy(), seed=8), p, overwrite=True)
    assert load(p).seed == 8


def test_unwritable_or_missing_folder_is_refused(tmp_path):
    with pytest.raises(MadgError, match="does not exist"):
        save(_toy(), tmp_path / "nope" / "d.h5")
    with pytest.raises(MadgError, match="is a directory"):
        save(_toy(), tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        import os

        if os.access(ro, os.W_OK):  # running as root: permissions do not bind
            pytest.skip("the folder stays writable for this user")
        with pytest.raises(MadgError, match="not writable"):
            save(_toy(), ro / "d.h5")
    finally:
        ro.chmod(0o700)


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    def boom(ds, path):
        with h5py.File(path, "w") as f:
            f.create_dataset("states", data=np.zeros(3))
        raise KeyboardInterrupt

    monkeypatch.setattr(dio, "_write", boom)
    with pytest.raises(KeyboardInterrupt):
        save(_toy(), tmp_path / "d.h5")
    assert list(tmp_path.iterdir()) == []


def test_truncated_file_is_reported(tmp_path):
    p = save(_toy(E=50, T=30), tmp_path / "d.h5")
    data = p.read_bytes()
    (tmp_path / "t.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated") as e:
        load(tmp_path / "t.h5")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_text("hello"), "not an HDF5 file"),
        (lambda p: p.write_bytes(b""), "not an HDF5 file"),
        (lambda p: h5py.File(p, "w").close(), "not a madg data set"),
        (lambda p: _h5(p, demo_data=np.zeros((20, 3, 2))), "demo_data layout"),
        (lambda p: _h5(p, attrs={"format": "madg-dataset", "format_version": 99}),
         "format version 99"),
        (lambda p: _h5(p, attrs={"format": "madg-dataset", "format_version": 1}),
         "missing dataset 'states'"),
        (lambda p: _h5(p, attrs={"format": "madg-dataset", "format_version": 1},
                       states=np.zeros((2, 3, 2))), "'states' must be a 4-d array"),
        (lambda p: _h5(p, attrs={"format": "madg-dataset", "format_version": 1},
                       states=np.zeros((2, 4, 2, 4)), controls=np.zeros((2, 2, 2, 2)),
                       split=np.zeros(2)), "controls must be"),
        (lambda p: _h5(p, attrs={"format": "madg-dataset", "format_version": 1},
                       states=np.zeros((2, 4, 2, 4)), split=np.zeros(3)), "split must be"),
    ],
)
def test_foreign_or_inconsistent_files_give_one_line_errors(tmp_path, make, message):
    p = tmp_path / "x.h5"
    make(p)
    with pytest.raises(DataError, match=message) as e:
        load(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        load(tmp_path / "missing.h5")


def _h5(path, attrs=None, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        for k, v in arrays.items():
            f.create_dataset(k, data=v)


def test_settings_path_is_beside_the_output(tmp_path):
    assert settings_path(tmp_path / "a.h5") == tmp_path / "a.h5.settings.json"
