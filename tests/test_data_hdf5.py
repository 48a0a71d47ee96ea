from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from clare.data import DatasetError, EpisodeDataset, FeatureSchema
from clare.data.hdf5 import read_hdf5, write_hdf5
from tests.datasets import random_dataset


def tiny_dataset(lengths: tuple[int, ...] = (3, 5, 4)) -> EpisodeDataset:
    schema = FeatureSchema(state_dim=5, action_dim=2, cameras={"agentview": (8, 8), "eye_in_hand": (6, 8)})
    return random_dataset(schema, lengths, seed=1, task="put the bowl on plate {}", fps=10)


def libero_file(
    path: Path, demos: int = 11, length: int = 4, instruction: str = "open the top drawer"
) -> Path:
    """A file shaped like LIBERO's: problem_info JSON in data.attrs, named obs keys per demo."""
    rng = np.random.default_rng(2)
    with h5py.File(path, "w") as file:
        data = file.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen",
                "domain_name": "robosuite",
                "language_instruction": instruction,
            }
        )
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen", "env_kwargs": {}})
        data.attrs["total"] = demos * length
        for n in range(demos):
            demo = data.create_group(f"demo_{n}")
            demo.attrs["num_samples"] = length
            demo.create_dataset("actions", data=np.full((length, 7), n, dtype=np.float64))
            demo.create_dataset("states", data=rng.normal(size=(length, 9)))
            obs = demo.create_group("obs")
            obs.create_dataset("agentview_rgb", data=rng.integers(0, 256, (length, 8, 8, 3), dtype=np.uint8))
            obs.create_dataset(
                "eye_in_hand_rgb", data=rng.integers(0, 256, (length, 8, 8, 3), dtype=np.uint8)
            )
            obs.create_dataset("joint_states", data=np.full((length, 7), 3.0))
            obs.create_dataset("gripper_states", data=np.full((length, 2), 2.0))
            obs.create_dataset("ee_pos", data=np.full((length, 3), 1.0))
    return path


def _raises(path: Path, code: str, *fragments: str, **kwargs: Any) -> None:
    with pytest.raises(DatasetError) as caught:
        read_hdf5(path, **kwargs)
    assert caught.value.code == code, caught.value
    for fragment in fragments:
        assert fragment in str(caught.value), (fragment, str(caught.value))


def test_round_trip_keeps_arrays_tasks_and_state_split(tmp_path: Path) -> None:
    original = tiny_dataset()
    path = write_hdf5(original, tmp_path / "demos.hdf5", state_keys={"joint_states": 3, "ee_pos": 2})
    with h5py.File(path) as file:
        assert sorted(file["data/demo_1/obs"]) == [
            "agentview_rgb",
            "ee_pos",
            "eye_in_hand_rgb",
            "joint_states",
        ]
        assert file["data/demo_1/obs/ee_pos"].shape == (5, 2)
        assert file["data/demo_1"].attrs["num_samples"] == 5
    loaded = read_hdf5(path)
    assert loaded.schema == original.schema
    assert loaded.fps == 10
    assert [e.task for e in loaded.episodes] == [e.task for e in original.episodes]
    for ours, theirs in zip(original.episodes, loaded.episodes, strict=True):
        np.testing.assert_array_equal(ours.state, theirs.state)
        np.testing.assert_array_equal(ours.action, theirs.action)
        for cam in original.schema.camera_names:
            np.testing.assert_array_equal(ours.images[cam], theirs.images[cam])
    assert not [p for p in tmp_path.iterdir() if p.name != "demos.hdf5"]


def test_libero_layout_maps_cameras_state_and_instruction(tmp_path: Path) -> None:
    dataset = read_hdf5(libero_file(tmp_path / "libero.hdf5"))
    assert dataset.schema == FeatureSchema(
        state_dim=12, action_dim=7, cameras={"agentview": (8, 8), "eye_in_hand": (8, 8)}
    )
    assert dataset.tasks == ["open the top drawer"]
    assert dataset.fps == 20
    # demos in numeric order: demo_10 comes last, not after demo_1
    assert [int(e.action[0, 0]) for e in dataset.episodes] == list(range(11))
    # low-dimensional keys concatenated in sorted order: ee_pos, gripper_states, joint_states
    np.testing.assert_array_equal(dataset.episodes[0].state[0], [1, 1, 1, 2, 2, 3, 3, 3, 3, 3, 3, 3])


def test_declared_state_keys_and_cameras(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "libero.hdf5", demos=2)
    dataset = read_hdf5(path, state_keys=["gripper_states", "ee_pos"], cameras=["agentview"], task="custom")
    np.testing.assert_array_equal(dataset.episodes[1].state[0], [2, 2, 1, 1, 1])
    assert dataset.schema.camera_names == ["agentview"]
    assert dataset.tasks == ["custom"]
    _raises(path, "schema_mismatch", "'ee_ori'", state_keys=["ee_ori"])
    _raises(path, "schema_mismatch", "'frontview'", cameras=["frontview"])


def test_robomimic_layout_uses_env_args(tmp_path: Path) -> None:
    path = tmp_path / "robomimic.hdf5"
    with h5py.File(path, "w") as file:
        data = file.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 25}}
        )
        demo = data.create_group("demo_0")
        demo.create_dataset("actions", data=np.zeros((3, 7), np.float32))
        demo.create_dataset("obs/robot0_eef_pos", data=np.zeros((3, 3), np.float32))
        demo.create_dataset("obs/agentview_image", data=np.zeros((3, 4, 4, 3), np.uint8))
        demo.create_dataset("obs/agentview_depth", data=np.zeros((3, 4, 4, 1), np.float32))
    dataset = read_hdf5(path)
    assert dataset.tasks == ["Lift"]
    assert dataset.fps == 25
    assert dataset.schema == FeatureSchema(state_dim=3, action_dim=7, cameras={"agentview": (4, 4)})


def test_nan_in_actions(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        file["data/demo_1/actions"][2, 3] = np.nan
    _raises(path, "non_finite", "demo_1/actions")


def test_inf_in_state(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        file["data/demo_0/obs/ee_pos"][1, 0] = np.inf
    _raises(path, "non_finite", "demo_0/obs/ee_pos")


def test_obs_length_must_match_actions(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        del file["data/demo_1/obs/ee_pos"]
        file["data/demo_1/obs"].create_dataset("ee_pos", data=np.ones((3, 3)))
    _raises(path, "corrupt_file", "demo_1/obs/ee_pos", "3 frames")


def test_inconsistent_state_shape_across_demos(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        del file["data/demo_1/obs/ee_pos"]
        file["data/demo_1/obs"].create_dataset("ee_pos", data=np.ones((4, 4)))
    _raises(path, "schema_mismatch", "demo_1", "13", "12")


def test_wrong_image_dtype(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=1)
    with h5py.File(path, "a") as file:
        del file["data/demo_0/obs/agentview_rgb"]
        file["data/demo_0/obs"].create_dataset("agentview_rgb", data=np.zeros((4, 8, 8, 3), np.float32))
    _raises(path, "schema_mismatch", "agentview_rgb", "float32")


def test_empty_demo_and_no_demos(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        demo = file["data"].create_group("demo_2")
        demo.create_dataset("actions", data=np.zeros((0, 7)))
        demo.create_dataset("obs/ee_pos", data=np.zeros((0, 3)))
    _raises(path, "empty", "demo_2")
    empty = tmp_path / "none.hdf5"
    with h5py.File(empty, "w") as file:
        file.create_group("data")
    _raises(empty, "empty", "demo_N")


def test_num_samples_must_match(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=1)
    with h5py.File(path, "a") as file:
        file["data/demo_0"].attrs["num_samples"] = 9
    _raises(path, "corrupt_file", "num_samples is 9")


def test_missing_instruction(tmp_path: Path) -> None:
    path = tmp_path / "x.hdf5"
    with h5py.File(path, "w") as file:
        file.create_dataset("data/demo_0/actions", data=np.zeros((2, 2)))
        file.create_dataset("data/demo_0/obs/ee_pos", data=np.zeros((2, 3)))
    _raises(path, "schema_mismatch", "no task instruction")
    assert read_hdf5(path, task="push the block").tasks == ["push the block"]


def test_not_an_hdf5_file(tmp_path: Path) -> None:
    path = tmp_path / "x.hdf5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n but truncated")
    _raises(path, "corrupt_file", "x.hdf5")


def test_external_links_are_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.hdf5"
    with h5py.File(outside, "w") as file:
        file.create_dataset("secret", data=np.zeros((4, 3)))
    path = libero_file(tmp_path / "x.hdf5", demos=1)
    with h5py.File(path, "a") as file:
        file["data/demo_0/obs/extra"] = h5py.ExternalLink(str(outside), "/secret")
    _raises(path, "unsafe_archive", "demo_0/obs/extra", "ExternalLink")


def test_declared_size_limit(tmp_path: Path) -> None:
    _raises(libero_file(tmp_path / "x.hdf5", demos=2), "too_large", "1000 bytes", max_bytes=1000)


def test_inconsistent_image_size_across_demos(tmp_path: Path) -> None:
    path = libero_file(tmp_path / "x.hdf5", demos=2)
    with h5py.File(path, "a") as file:
        del file["data/demo_1/obs/agentview_rgb"]
        file["data/demo_1/obs"].create_dataset("agentview_rgb", data=np.zeros((4, 6, 8, 3), np.uint8))
    _raises(path, "schema_mismatch", "demo_1", "camera agentview", "(6, 8, 3)", "(8, 8, 3)")


def test_the_frame_limit_is_checked_from_declared_shapes_before_reading(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import clare.data.hdf5 as hdf5_module

    path = tmp_path / "long.hdf5"
    with h5py.File(path, "w") as file:
        demo = file.create_group("data/demo_0")
        demo.attrs["language_instruction"] = "push"
        demo.create_dataset("actions", shape=(100_001, 2), dtype="f4", chunks=(4096, 2))
        demo.create_dataset("obs/state", shape=(100_001, 4), dtype="f4", chunks=(4096, 4))
    monkeypatch.setattr(hdf5_module, "_read_demo", lambda *_: pytest.fail("a demo was read"))
    with pytest.raises(DatasetError) as caught:
        read_hdf5(path)
    assert caught.value.code == "too_large" and "100001 frames (limit 100000)" in caught.value.message
