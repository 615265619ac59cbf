"""Reliability of the data stage: outputs that are not regular files or are inputs are
refused, import's --split, the demo_data round trip's dynamics, non-finite settings,
the memory estimate, and generation that does not depend on --batch-size."""

from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from madg.data import GenerateSettings, generate, load, save
from madg.data.convert import export_arrays, export_demo_data, import_arrays, import_demo_data
from madg.data.generate import resolve
from madg.data.io import check_output
from madg.data.memory import estimate_memory
from madg.errors import DataError, MadgError


def test_check_output_refuses_what_is_not_a_regular_file(tmp_path):
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    with pytest.raises(MadgError, match="not a regular file"):
        check_output(fifo, overwrite=True)
    (tmp_path / "real").write_text("x")
    link = tmp_path / "link"
    link.symlink_to(fifo)
    with pytest.raises(MadgError, match="not a regular file"):
        check_output(link, overwrite=True)
    assert check_output(tmp_path / "real", overwrite=True) == tmp_path / "real"
    # The same file under another name is still the input.
    alias = tmp_path / ".." / tmp_path.name / "real"
    with pytest.raises(MadgError, match="input"):
        check_output(tmp_path / "real", overwrite=True, inputs=[alias])
    assert stat.S_ISFIFO(fifo.lstat().st_mode)  # untouched


def test_demo_data_round_trip_keeps_the_dynamics(small_crossing, tmp_path):
    # Double integrators have the layout's sizes (4 states, 2 controls per agent).
    p = export_demo_data(small_crossing, tmp_path / "d.h5")
    back = import_demo_data(p)
    assert back.dynamics == "double_integrator"
    assert torch.equal(back.states, small_crossing.states)
    # The prior work's files carry no dynamics: unicycles.
    with h5py.File(p, "r+") as f:
        del f.attrs["dynamics"]
    assert import_demo_data(p).dynamics == "unicycle"


def test_import_split_explicit_wins_over_the_file(small_crossing, tmp_path):
    p = export_arrays(small_crossing, tmp_path / "d.npz")
    kept = import_arrays(p)
    assert torch.equal(kept.split, small_crossing.split)  # the file's split
    mine = import_arrays(p, split=(0.0, 0.0, 1.0))
    assert (mine.split == 2).all()
    with pytest.raises(MadgError, match="split"):
        import_arrays(p, split=(0.5, 0.5, 0.5))
    with pytest.raises(MadgError, match="split"):
        import_arrays(p, split=(math.nan, 0.5, 0.5))
    arrays = dict(np.load(p))
    arrays["split"] = np.full_like(arrays["split"], 7)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match="split"):
        import_arrays(tmp_path / "bad.npz")


def test_npz_float_ids_are_refused_not_truncated(small_crossing, tmp_path):
    arrays = dict(np.load(export_arrays(small_crossing, tmp_path / "d.npz")))
    E, N = arrays["states"].shape[0], arrays["states"].shape[2]
    arrays["agent_ids"] = np.tile([0.2, 0.7], (E, 1))[:, :N]
    np.savez(tmp_path / "f.npz", **arrays)
    with pytest.raises(DataError, match="integers"):
        import_arrays(tmp_path / "f.npz")
    arrays["agent_ids"] = np.tile([3.0, 5.0], (E, 1))[:, :N]  # whole numbers are fine
    np.savez(tmp_path / "w.npz", **arrays)
    assert import_arrays(tmp_path / "w.npz").agent_ids[0].tolist() == [3, 5]


def test_nan_private_parameters_are_refused_on_load(small_crossing, tmp_path):
    p = save(small_crossing, tmp_path / "d.h5")
    with h5py.File(p, "r+") as f:
        v = f["params/weights"][...]
        v[0, 0, 0] = np.nan
        f["params/weights"][...] = v
    with pytest.raises(DataError, match="NaN"):
        load(p)


@pytest.mark.parametrize("field", ["temperature", "process_noise", "control_noise",
                                   "tolerance", "dt"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_generate_settings_are_refused(small_settings, field, value):
    with pytest.raises(MadgError, match=field):
        resolve(replace(small_settings, **{field: value}))


@pytest.mark.parametrize("options", ['{"horizon": 2.5}', '{"path_length": null}',
                                     '{"path_length": "far"}', '{"path_length": [1, NaN]}',
                                     '{"random_initial": 1}'])
def test_options_of_the_wrong_type_are_refused(options):
    scenario = "maxent-madg" if "random_initial" in options else "crossing"
    with pytest.raises(MadgError, match=json.loads(options.replace("NaN", "0")).popitem()[0]):
        resolve(GenerateSettings(scenario=scenario, episodes=2, options=options))


def test_the_horizon_range_message_is_one_bound():
    for h in (-3, 0):
        with pytest.raises(MadgError, match=">= 1"):
            resolve(GenerateSettings(episodes=2, horizon=h))


def test_memory_estimate_refuses_impossible_runs_before_work():
    with pytest.raises(MadgError, match="memory"):
        resolve(GenerateSettings(episodes=10, horizon=10_000_000))
    with pytest.raises(MadgError, match="memory"):
        resolve(GenerateSettings(episodes=100_000_000_000))
    # The default run fits in a few GB; the estimate grows with the batch, not only E.
    plan = resolve(GenerateSettings())
    assert estimate_memory(plan) < 3 * 2**30
    small_batch = resolve(GenerateSettings(batch_size=10))
    assert estimate_memory(small_batch) < estimate_memory(plan)


@pytest.mark.slow
def test_generation_does_not_depend_on_the_batch_size():
    """200 crossing episodes in batches of 7 equal the one-batch run exactly (the line
    search's decisions are per game: before, one episode took one solver iteration
    fewer with --batch-size 7 and differed by 1.07e-6)."""
    s = GenerateSettings(scenario="crossing", episodes=200, seed=0)
    one, sevens = generate(s), generate(replace(s, batch_size=7))
    assert torch.equal(one.episode_index, sevens.episode_index)
    assert torch.equal(one.states, sevens.states)
    assert torch.equal(one.controls, sevens.controls)
    assert one.stats["generation"] == sevens.stats["generation"]
