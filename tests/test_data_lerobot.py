from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from clare.data import DatasetError, EpisodeDataset, FeatureSchema
from clare.data.lerobot import read_lerobot, write_lerobot
from tests.datasets import random_dataset

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def tiny_dataset(lengths: tuple[int, ...] = (3, 5, 4), seed: int = 0) -> EpisodeDataset:
    schema = FeatureSchema(state_dim=3, action_dim=2, cameras={"front": (8, 8), "wrist": (6, 8)})
    return random_dataset(schema, lengths, seed=seed)


@pytest.fixture
def written(tmp_path: Path) -> Path:
    return write_lerobot(tiny_dataset(), tmp_path / "dataset")


def _edit_info(root: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


def _replace_column(root: Path, name: str, array: pa.Array) -> None:
    table = pq.read_table(root / DATA)
    table = table.set_column(table.column_names.index(name), name, array)
    pq.write_table(table, root / DATA)


def _state_with(root: Path, value: float, row: int) -> pa.Array:
    table = pq.read_table(root / DATA)
    state = np.stack(table.column("observation.state").to_pylist()).astype(np.float32)
    state[row, 1] = value
    return pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 3)


def _raises(root: Path, code: str, *fragments: str) -> DatasetError:
    with pytest.raises(DatasetError) as caught:
        read_lerobot(root)
    assert caught.value.code == code, caught.value
    for fragment in fragments:
        assert fragment in str(caught.value), (fragment, str(caught.value))
    return caught.value


def test_round_trip_keeps_arrays_tasks_and_fps(written: Path) -> None:
    original = tiny_dataset()
    loaded = read_lerobot(written)
    assert loaded.schema == original.schema
    assert loaded.fps == 15
    assert [e.task for e in loaded.episodes] == [e.task for e in original.episodes]
    for ours, theirs in zip(original.episodes, loaded.episodes, strict=True):
        np.testing.assert_array_equal(ours.state, theirs.state)
        np.testing.assert_array_equal(ours.action, theirs.action)
        for cam in original.schema.camera_names:
            np.testing.assert_array_equal(ours.images[cam], theirs.images[cam])


def test_layout_follows_lerobot_v3(written: Path) -> None:
    info = json.loads((written / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (3, 12, 2, 15)
    assert info["data_path"].format(chunk_index=0, file_index=0) == DATA
    assert info["features"]["observation.images.wrist"]["dtype"] == "image"
    assert info["features"]["observation.images.wrist"]["shape"] == [6, 8, 3]
    assert info["features"]["action"] == {"dtype": "float32", "shape": [2], "names": ["action_0", "action_1"]}

    data = pq.read_table(written / DATA)
    expected = {
        "observation.state",
        "action",
        "episode_index",
        "frame_index",
        "index",
        "timestamp",
        "task_index",
    }
    assert expected | {"observation.images.front", "observation.images.wrist"} == set(data.column_names)
    assert data.column("observation.images.front").type.names == ["bytes", "path"]
    assert data.column("index").to_pylist() == list(range(12))
    assert data.column("frame_index").to_pylist()[:4] == [0, 1, 2, 0]
    np.testing.assert_allclose(data.column("timestamp").to_pylist()[:3], [0, 1 / 15, 2 / 15], rtol=1e-6)

    episodes = pq.read_table(written / EPISODES).to_pylist()
    assert [(e["length"], e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [
        (3, 0, 3),
        (5, 3, 8),
        (4, 8, 12),
    ]
    assert episodes[1]["tasks"] == ["task 1"]

    tasks = pq.read_table(written / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "task 0"}, {"task_index": 1, "task": "task 1"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    stats = json.loads((written / "meta/stats.json").read_text())
    state = np.concatenate([e.state for e in tiny_dataset().episodes])
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(axis=0), rtol=1e-5)
    assert stats["observation.state"]["count"] == [12]
    assert np.asarray(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)


def test_write_refuses_a_non_empty_target_and_leaves_nothing_on_failure(
    tmp_path: Path, written: Path
) -> None:
    with pytest.raises(FileExistsError):
        write_lerobot(tiny_dataset(), written)
    bad = tiny_dataset()
    bad.episodes[0].action[0, 0] = np.nan
    with pytest.raises(DatasetError):
        write_lerobot(bad, tmp_path / "bad")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset"]


def test_missing_info_json(written: Path) -> None:
    (written / "meta/info.json").unlink()
    _raises(written, "corrupt_file", "meta/info.json", "missing")


def test_unparseable_info_json(written: Path) -> None:
    (written / "meta/info.json").write_text('{"fps": 15, "features": ')
    _raises(written, "corrupt_file", "meta/info.json", "not valid JSON")


def test_old_codebase_version_is_named(written: Path) -> None:
    _edit_info(written, lambda info: info.update(codebase_version="v2.1"))
    _raises(written, "corrupt_file", "v2.1")


def test_missing_required_feature(written: Path) -> None:
    _edit_info(written, lambda info: info["features"].pop("action"))
    _raises(written, "schema_mismatch", "'action'")


def test_wrong_shape_against_info(written: Path) -> None:
    _edit_info(written, lambda info: info["features"]["observation.state"].update(shape=[4]))
    _raises(written, "schema_mismatch", "observation.state", "(3,)", "(4,)")


def test_wrong_image_shape_against_info(written: Path) -> None:
    _edit_info(written, lambda info: info["features"]["observation.images.front"].update(shape=[8, 9, 3]))
    _raises(written, "schema_mismatch", "observation.images.front", "8x8", "8x9")


def test_wrong_dtype_in_info(written: Path) -> None:
    _edit_info(written, lambda info: info["features"]["action"].update(dtype="int64"))
    _raises(written, "schema_mismatch", "'action'", "int64")


def test_column_dtype_disagreeing_with_info(written: Path) -> None:
    table = pq.read_table(written / DATA)
    state = np.stack(table.column("observation.state").to_pylist())
    _replace_column(
        written, "observation.state", pa.array(list(state.astype(np.float64)), pa.list_(pa.float64()))
    )
    _raises(written, "schema_mismatch", "observation.state", "double", "float32")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_values(written: Path, value: float) -> None:
    _replace_column(written, "observation.state", _state_with(written, value, row=4))
    _raises(written, "non_finite", "episode 1", "observation.state")


def test_zero_length_episode(written: Path) -> None:
    rows = pq.read_table(written / EPISODES).to_pylist()
    rows.append(
        {**rows[-1], "episode_index": 3, "length": 0, "dataset_from_index": 12, "dataset_to_index": 12}
    )
    pq.write_table(pa.Table.from_pylist(rows), written / EPISODES)
    _edit_info(written, lambda info: info.update(total_episodes=4))
    _raises(written, "empty", "episode 3")


def test_episode_length_must_match_metadata(written: Path) -> None:
    rows = pq.read_table(written / EPISODES).to_pylist()
    rows[1]["length"] = 6
    pq.write_table(pa.Table.from_pylist(rows), written / EPISODES)
    _raises(written, "corrupt_file", "episode 1", "spans frames 3..8", "length 6")
    rows[1]["dataset_to_index"] = 9
    pq.write_table(pa.Table.from_pylist(rows), written / EPISODES)
    _raises(written, "corrupt_file", "episode 1", "6 frames", "holds 5")


def test_total_frames_must_match_data(written: Path) -> None:
    _edit_info(written, lambda info: info.update(total_frames=13))
    _raises(written, "corrupt_file", "total_frames=13")


def test_video_feature_without_its_file_is_named(written: Path) -> None:
    _edit_info(written, lambda info: info["features"]["observation.images.wrist"].update(dtype="video"))
    _raises(written, "corrupt_file", "video_path")


def test_undecodable_image_is_named(written: Path) -> None:
    table = pq.read_table(written / DATA)
    column = table.column("observation.images.front").combine_chunks()
    images = column.field("bytes").to_pylist()
    images[2] = b"not a png"
    broken = pa.StructArray.from_arrays(
        [pa.array(images, pa.binary()), column.field("path")], names=["bytes", "path"]
    )
    _replace_column(written, "observation.images.front", broken)
    _raises(written, "corrupt_file", "observation.images.front", "frame 2")


def test_corrupt_parquet(written: Path) -> None:
    (written / DATA).write_bytes(b"PAR1 this is not parquet")
    _raises(written, "corrupt_file", DATA)


def test_decoded_size_limit(written: Path) -> None:
    with pytest.raises(DatasetError) as caught:
        read_lerobot(written, max_bytes=1000)
    assert caught.value.code == "too_large"


def test_episodes_spread_over_several_data_files(tmp_path: Path) -> None:
    original = tiny_dataset()
    root = write_lerobot(original, tmp_path / "split", file_size_mb=0)
    files = sorted(p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet"))
    assert files == [f"data/chunk-000/file-00{i}.parquet" for i in range(3)]
    episodes = pq.read_table(root / EPISODES).to_pylist()
    assert [e["data/file_index"] for e in episodes] == [0, 1, 2]
    loaded = read_lerobot(root)
    for ours, theirs in zip(original.episodes, loaded.episodes, strict=True):
        np.testing.assert_array_equal(ours.state, theirs.state)
        np.testing.assert_array_equal(ours.images["front"], theirs.images["front"])


def test_the_frame_limit_and_size_are_checked_from_metadata_before_data_is_read(
    written: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """meta/episodes' lengths and the data files' footers decide before any frame is decoded."""
    import clare.data.lerobot as lerobot_module

    read = lerobot_module._read_parquet

    def no_data(path: Path, what: str, *args: Any, **kwargs: Any) -> pa.Table:
        assert not what.startswith("data/"), f"{what} was read"
        return read(path, what, *args, **kwargs)

    monkeypatch.setattr(lerobot_module, "_read_parquet", no_data)
    with pytest.raises(DatasetError) as caught:
        read_lerobot(written, max_bytes=1000)
    assert caught.value.code == "too_large" and "declares" in caught.value.message
    meta = next((written / "meta" / "episodes").rglob("*.parquet"))
    table = pq.read_table(meta)
    lengths = table.column("length").to_pylist()
    lengths[0] = 100_001
    ends = np.cumsum(lengths)
    for name, values in (
        ("length", lengths),
        ("dataset_from_index", ends - lengths),
        ("dataset_to_index", ends),
    ):
        table = table.set_column(
            table.schema.get_field_index(name), name, pa.array(np.asarray(values, np.int64))
        )
    pq.write_table(table, meta)
    with pytest.raises(DatasetError) as caught:
        read_lerobot(written)
    assert caught.value.code == "too_large" and "100001 frames (limit 100000)" in caught.value.message
