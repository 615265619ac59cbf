"""Import and export: the prior work's demo_data layout both ways, generic .npz arrays
(state-only, any number of agents), and wrong-shaped inputs."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
import torch

from madg.data.convert import (
    detect_format,
    export_arrays,
    export_demo_data,
    import_arrays,
    import_demo_data,
)
from madg.data.scenarios import maxent_reference
from madg.errors import DataError, InvalidValueError
from madg.game.library import MAXENT_MADG_WEIGHTS


def test_demo_data_export_matches_the_prior_layout_and_imports_back(maxent_short, tmp_path):
    ds = maxent_short
    E, T1 = ds.num_episodes, ds.horizon + 1
    p = export_demo_data(ds, tmp_path / "demo.h5")
    with h5py.File(p) as f:
        arr = f["demo_data"][()]
    assert arr.shape == (20, T1, E) and arr.dtype == np.float64
    # Rows 0-7 states, 8-15 the zero-control reference, 16-19 controls (last column 0).
    np.testing.assert_array_equal(arr[0:8].transpose(2, 1, 0), ds.states.reshape(E, T1, 8).numpy())
    ref = maxent_reference(ds.states[:, 0].reshape(E, 8), ds.horizon, ds.dt)
    np.testing.assert_allclose(arr[8:16].transpose(2, 1, 0), ref.numpy(), atol=1e-12)
    np.testing.assert_array_equal(arr[16:20, :-1].transpose(2, 1, 0),
                                  ds.controls.reshape(E, T1 - 1, 4).numpy())
    assert (arr[16:20, -1] == 0).all()
    back = import_demo_data(p)
    assert torch.equal(back.states, ds.states) and torch.equal(back.controls, ds.controls)
    assert back.dynamics == "unicycle" and back.dt == 0.1
    assert torch.equal(back.params["weights"][0],
                       torch.tensor(MAXENT_MADG_WEIGHTS[2], dtype=torch.float64))
    assert detect_format(p) == "demo_data"


def test_demo_data_import_maps_rows_to_agents(tmp_path):
    F, T1, E = 30, 5, 4  # the prior work's three-agent variant
    arr = np.arange(F * T1 * E, dtype=np.float64).reshape(F, T1, E)
    with h5py.File(tmp_path / "d.jld2", "w") as f:
        f.create_dataset("demo_data", data=arr)
    ds = import_demo_data(tmp_path / "d.jld2")
    assert ds.states.shape == (E, T1, 3, 4) and ds.controls.shape == (E, T1 - 1, 3, 2)
    # Episode 2, time 1, agent 1's heading is state row 4 + 3 = 7.
    assert float(ds.states[2, 1, 1, 3]) == arr[7, 1, 2]
    # Agent 2's angular rate is control row 24 + 2 * 2 + 1 = 29.
    assert float(ds.controls[3, 0, 2, 1]) == arr[29, 0, 3]
    assert ds.params["weights"].shape == (E, 3, 3)
    assert torch.bincount(ds.split, minlength=3).sum() == E


@pytest.mark.parametrize(
    ("arr", "message"),
    [(np.zeros((21, 5, 3)), "10 per agent"), (np.zeros((20, 5)), "must be \\(features"),
     (np.zeros((20, 1, 3)), "at least 2 time steps")],
)
def test_demo_data_of_the_wrong_shape_is_refused(tmp_path, arr, message):
    with h5py.File(tmp_path / "d.h5", "w") as f:
        f.create_dataset("demo_data", data=arr)
    with pytest.raises(DataError, match=message):
        import_demo_data(tmp_path / "d.h5")


def test_demo_data_export_needs_controls_and_unicycle_sizes(small_crossing, tmp_path):
    from dataclasses import replace

    with pytest.raises(DataError, match="needs controls"):
        export_demo_data(replace(small_crossing, controls=None), tmp_path / "x.h5")
    positions = replace(small_crossing, states=small_crossing.states[..., :2].contiguous())
    with pytest.raises(DataError, match="4 states and 2 controls"):
        export_demo_data(positions, tmp_path / "x.h5")


def test_state_only_positions_of_five_agents_import(tmp_path):
    E, T1, N, dt = 3, 8, 5, 0.2
    t = torch.arange(T1, dtype=torch.float64) * dt
    vel = torch.randn(E, 1, N, 2, dtype=torch.float64)
    pos = torch.randn(E, 1, N, 2, dtype=torch.float64) + vel * t[None, :, None, None]
    np.savez(tmp_path / "p.npz", positions=pos.numpy(), dt=dt)
    ds = import_arrays(tmp_path / "p.npz")
    assert ds.states.shape == (E, T1, N, 4) and ds.controls is None and ds.num_agents == N
    # Finite-difference velocities of constant-velocity motion are the velocities.
    torch.testing.assert_close(ds.states[..., 2:], vel.expand(E, T1, N, 2))
    assert ds.stats["collision_rate"] is not None and ds.stats["goal_reach_rate"] is None
    raw = import_arrays(tmp_path / "p.npz", derive_velocity=False)
    assert raw.states.shape == (E, T1, N, 2)
    # One episode as a 3-d array.
    np.savez(tmp_path / "one.npz", positions=pos[0].numpy())
    assert import_arrays(tmp_path / "one.npz", dt=0.1).num_episodes == 1


def test_arrays_round_trip(small_crossing, tmp_path):
    p = export_arrays(small_crossing, tmp_path / "a.npz")
    assert detect_format(p) == "npz"
    back = import_arrays(p)
    assert torch.equal(back.states, small_crossing.states)
    assert torch.equal(back.controls, small_crossing.controls)
    for k in ("goal", "weights"):
        assert torch.equal(back.params[k], small_crossing.params[k])
    assert back.weight_names == small_crossing.weight_names
    assert torch.equal(back.split, small_crossing.split)
    assert torch.equal(back.episode_index, small_crossing.episode_index)
    assert back.dynamics == "double_integrator" and back.dt == small_crossing.dt
    assert back.stats["goal_reach_rate"] == small_crossing.stats["goal_reach_rate"]
    # the exported scenario comes back with its game (madg infer, the oracle need it)
    assert back.scenario == "crossing"
    from madg.data.scenarios import data_game

    index = torch.arange(3)
    a, b = data_game(small_crossing, index), data_game(back, index)
    x, u = small_crossing.states[:3], small_crossing.controls[:3]
    xs, us = x.reshape(3, x.shape[1], -1), u.reshape(3, u.shape[1], -1)
    from madg.solve.ilq import total_costs

    torch.testing.assert_close(total_costs(a, xs, us), total_costs(b, xs, us), rtol=0, atol=0)


def test_arrays_whose_settings_no_longer_fit_import_as_imported(small_crossing, tmp_path):
    """An exported file whose arrays were edited (steps cut, an agent dropped, weights of
    another size, positions only) is no longer its scenario's data: 'imported'."""
    p = export_arrays(small_crossing, tmp_path / "a.npz")
    base = dict(np.load(p))
    edits = {
        "cut": {"states": base["states"][:, :10], "controls": base["controls"][:, :9]},
        "one agent": {"states": base["states"][:, :, :1], "controls": base["controls"][:, :, :1],
                      "param_goal": base["param_goal"][:, :1],
                      "param_weights": base["param_weights"][:, :1]},
        "weights": {"param_weights": base["param_weights"][..., :2],
                    "weight_names": base["weight_names"][:2]},
        "no weights": {"param_weights": None},
        "positions": {"states": None, "controls": None, "positions": base["states"][..., :2]},
    }
    for what, change in edits.items():
        arrays = {**base, **change}
        arrays = {k: v for k, v in arrays.items() if v is not None}
        np.savez(tmp_path / "e.npz", **arrays)
        assert import_arrays(tmp_path / "e.npz").scenario == "imported", what


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"states": np.zeros((2, 5, 2, 4)), "controls": np.zeros((2, 5, 2, 2))},
         "'controls' must be \\(E=2, T=4, N=2, m\\)"),
        ({"states": np.zeros((2, 5, 2, 4)), "controls": np.zeros((2, 4, 3, 2))}, "'controls'"),
        ({"positions": np.zeros((2, 5, 2, 3))}, "'positions' must be \\(E, T\\+1, N, 2\\)"),
        ({"states": np.zeros((5, 2))}, "must be \\(E, T\\+1, N, n\\)"),
        ({"states": np.zeros((2, 5, 2, 4)), "positions": np.zeros((2, 5, 2, 2))}, "exactly one"),
        ({"controls": np.zeros((2, 4, 2, 2))}, "exactly one"),
        ({"states": np.zeros((2, 5, 2, 4)), "param_goal": np.zeros((3, 2, 2))}, "'param_goal'"),
        ({"states": np.zeros((2, 5, 2, 4)), "split": np.zeros(3)}, "'split' must be"),
        ({"states": np.full((2, 5, 2, 4), np.nan)}, "NaN"),
        ({"states": np.array([["a"]])}, "must be"),
    ],
)
def test_wrong_arrays_give_one_line_errors(tmp_path, arrays, message):
    np.savez(tmp_path / "x.npz", dt=0.1, **arrays)
    with pytest.raises(DataError, match=message) as e:
        import_arrays(tmp_path / "x.npz")
    assert "\n" not in str(e.value)


def test_missing_dt_and_non_npz_files(tmp_path):
    np.savez(tmp_path / "x.npz", positions=np.zeros((1, 3, 2, 2)))
    with pytest.raises(DataError, match="pass the time step"):
        import_arrays(tmp_path / "x.npz")
    (tmp_path / "y.npz").write_text("not a zip")
    with pytest.raises(DataError, match="not a readable .npz"):
        import_arrays(tmp_path / "y.npz")
    with pytest.raises(DataError, match="neither"):
        (tmp_path / "z.h5").write_text("plain text")
        detect_format(tmp_path / "z.h5")


def _padded(tmp_path, name: str = "positions", controls: bool = False):
    """Six episodes of three agents, episodes 1 and 4 ending early (NaN-padded) and, with
    ``controls``, episode 2's controls missing a value."""
    g = torch.Generator().manual_seed(5)
    E, T1, N = 6, 9, 3
    width = 2 if name == "positions" else 4
    x = torch.randn(E, T1, N, width, generator=g, dtype=torch.float64)
    x[1, 6:] = math.nan
    x[4, 7:, 2] = math.nan
    arrays = {name: x.numpy(), "dt": 0.1, "split": np.array([0, 0, 0, 1, 1, 2]),
              "param_goal": torch.randn(E, N, 2, generator=g, dtype=torch.float64).numpy()}
    if controls:
        u = torch.randn(E, T1 - 1, N, 2, generator=g, dtype=torch.float64)
        u[2, 3, 1, 0] = math.inf
        arrays["controls"] = u.numpy()
    np.savez(tmp_path / "pad.npz", **arrays)
    return tmp_path / "pad.npz", arrays


@pytest.mark.parametrize("name", ["positions", "states"])
def test_episodes_with_missing_values_are_named_or_dropped(tmp_path, name):
    path, arrays = _padded(tmp_path, name)
    with pytest.raises(DataError, match=f"2 of 6 episodes have missing .*episode 1, "
                                        f"'{name}' of agent 0 from step 6.*--incomplete drop"
                       ) as e:
        import_arrays(path)
    assert "\n" not in str(e.value) and "velocities" not in str(e.value)
    ds = import_arrays(path, incomplete="drop")
    keep = [0, 2, 3, 5]
    assert ds.num_episodes == 4 and ds.settings["dropped_incomplete"] == 2
    torch.testing.assert_close(ds.states[..., :2],
                               torch.from_numpy(arrays[name][keep][..., :2]))
    # The per-episode arrays follow their episodes.
    assert ds.split.tolist() == [0, 0, 1, 2]
    torch.testing.assert_close(ds.params["goal"], torch.from_numpy(arrays["param_goal"][keep]))
    assert bool(torch.isfinite(ds.states).all())


def test_missing_controls_drop_their_episode_and_nothing_left_is_an_error(tmp_path):
    path, _ = _padded(tmp_path, "states", controls=True)
    ds = import_arrays(path, incomplete="drop")
    assert ds.num_episodes == 3 and ds.controls is not None  # episodes 0, 3, 5
    assert bool(torch.isfinite(ds.controls).all())
    np.savez(tmp_path / "all.npz", positions=np.full((2, 5, 2, 2), np.nan), dt=0.1)
    with pytest.raises(DataError, match="every one of the 2 episodes"):
        import_arrays(tmp_path / "all.npz", incomplete="drop")
    with pytest.raises(InvalidValueError, match="unknown incomplete"):
        import_arrays(tmp_path / "missing.npz", incomplete="fill")  # before any reading
