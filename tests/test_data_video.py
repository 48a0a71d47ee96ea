"""LeRobot v3 video cameras (AV1, H.264, HEVC) and state split across several observation keys."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from clare.data import DatasetError, FeatureSchema, load_dataset
from clare.data.lerobot import read_lerobot
from tests.lerobot_video import camera_dataset, video_dataset

CAMERAS = {"front": (48, 64), "wrist": (64, 64)}
MAX_MEAN_ERROR = 8.0  # mean |decoded - original| over pixels: yuv420p and a lossy codec


def _assert_frame_exact(original: np.ndarray, decoded: np.ndarray) -> None:
    """Each decoded frame is close to its own original and closer to it than to any other frame."""
    assert decoded.shape == original.shape and decoded.dtype == np.uint8
    errors = np.abs(decoded[:, None].astype(np.int16) - original[None].astype(np.int16)).mean(axis=(2, 3, 4))
    np.testing.assert_array_equal(errors.argmin(axis=1), np.arange(len(original)))
    assert errors.diagonal().max() < MAX_MEAN_ERROR, errors.diagonal()


@pytest.mark.parametrize("codec", ["av1", "h264", "hevc"])
def test_video_cameras_decode_frame_exact(tmp_path: Path, codec: str) -> None:
    original = camera_dataset((6, 9, 5), CAMERAS)
    root = video_dataset(original, tmp_path / "video", codec=codec)
    loaded = read_lerobot(root)
    assert loaded.schema == original.schema
    assert loaded.ignored == {}
    for ours, theirs in zip(original.episodes, loaded.episodes, strict=True):
        np.testing.assert_array_equal(ours.state, theirs.state)
        for cam in CAMERAS:
            _assert_frame_exact(ours.images[cam], theirs.images[cam])


def test_episode_start_and_video_fps_come_from_the_timestamps(tmp_path: Path) -> None:
    """Episodes stored out of order in a video at twice the dataset's fps, with other frames between."""
    original = camera_dataset((5, 7, 4), {"front": (48, 64)})
    root = video_dataset(original, tmp_path / "video", order=[2, 0, 1], fps_factor=2)
    loaded = read_lerobot(root)
    for ours, theirs in zip(original.episodes, loaded.episodes, strict=True):
        _assert_frame_exact(ours.images["front"], theirs.images["front"])


def test_a_video_shorter_than_its_episodes_is_named(tmp_path: Path) -> None:
    root = video_dataset(camera_dataset((5, 7), {"front": (48, 64)}), tmp_path / "video")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = "videos/observation.images.front/from_timestamp"
    table = table.set_column(table.column_names.index(column), column, pa.array([0.0, 1.0]))
    pq.write_table(table, path)
    with pytest.raises(DatasetError) as caught:
        read_lerobot(root)
    assert caught.value.code == "corrupt_file"
    assert "observation.images.front" in str(caught.value) and "no frame at" in str(caught.value)


def test_a_broken_video_file_is_named(tmp_path: Path) -> None:
    root = video_dataset(camera_dataset((5,), {"front": (48, 64)}), tmp_path / "video")
    video = next(root.glob("videos/**/*.mp4"))
    video.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DatasetError) as caught:
        read_lerobot(root)
    assert caught.value.code == "corrupt_file" and "file-000.mp4" in str(caught.value)
    assert str(tmp_path) not in str(caught.value)


def test_a_state_only_read_never_opens_a_video(tmp_path: Path) -> None:
    root = video_dataset(camera_dataset((5, 6), CAMERAS), tmp_path / "video")
    shutil.rmtree(root / "videos")  # nothing to decode: a reader that tried would fail
    for loaded in (load_dataset(root, schema=FeatureSchema(3, 2)), load_dataset(root, cameras=())):
        assert loaded.schema == FeatureSchema(3, 2)
        assert set(loaded.ignored) == {"observation.images.front", "observation.images.wrist"}


def test_decoding_cost_is_paid_once_per_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """All episodes of a camera share one file, opened once; its cost is measured here."""
    import av

    original = camera_dataset((40,) * 10, {"front": (64, 64)})
    root = video_dataset(original, tmp_path / "video")
    opened: list[str] = []
    real_open = av.open

    def counting_open(path: str, *args: object, **kwargs: object) -> object:
        opened.append(Path(path).name)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(av, "open", counting_open)
    start = time.perf_counter()
    loaded = read_lerobot(root)
    elapsed = time.perf_counter() - start
    assert opened == ["file-000.mp4"]
    frames = loaded.num_frames
    print(f"decoded {frames} 64x64 AV1 frames in {elapsed:.3f} s ({1e3 * elapsed / frames:.3f} ms/frame)")
    assert elapsed < 30


# ------------------------------------------------------------------------------- several state keys


def add_state_key(root: Path, key: str, values: np.ndarray) -> None:
    """Add a float32 vector feature ``key`` (one row per frame, in data order) to a LeRobot dataset."""
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    pq.write_table(table.append_column(key, column), path)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"][key] = {"dtype": "float32", "shape": [values.shape[1]], "names": None}
    info_path.write_text(json.dumps(info))


@pytest.fixture
def two_key_dataset(tmp_path: Path) -> tuple[Path, np.ndarray]:
    from clare.data.lerobot import write_lerobot

    original = camera_dataset((4, 6), {"front": (8, 8)})
    root = write_lerobot(original, tmp_path / "two-keys")
    environment = np.arange(10 * 5, dtype=np.float32).reshape(10, 5)
    add_state_key(root, "observation.environment_state", environment)
    return root, environment


def test_state_keys_concatenate_in_the_declared_order(two_key_dataset: tuple[Path, np.ndarray]) -> None:
    root, environment = two_key_dataset
    default = read_lerobot(root)
    assert default.schema.state_dim == 3
    assert default.ignored == {
        "observation.environment_state": "not one of the state keys ['observation.state']"
    }
    keys = ["observation.environment_state", "observation.state"]
    both = read_lerobot(root, state_keys=keys)
    assert both.schema.state_keys == (("observation.environment_state", 5), ("observation.state", 3))
    assert both.schema.state_dim == 8 and both.ignored == {}
    np.testing.assert_array_equal(both.episodes[0].state[:, :5], environment[:4])
    np.testing.assert_array_equal(both.episodes[1].state[:, 5:], default.episodes[1].state)
    assert FeatureSchema.from_dict(both.schema.to_dict()) == both.schema
    assert "state_keys" not in default.schema.to_dict()


def test_a_policy_state_key_the_dataset_lacks_says_what_it_has(
    two_key_dataset: tuple[Path, np.ndarray],
) -> None:
    root, _ = two_key_dataset
    wants = FeatureSchema(7, 2, state_keys=(("observation.state", 3), ("observation.joint_velocity", 4)))
    with pytest.raises(DatasetError) as caught:
        load_dataset(root, schema=wants)
    message = str(caught.value)
    assert caught.value.code == "schema_mismatch"
    assert "observation.joint_velocity" in message and "observation.environment_state" in message


def test_a_state_key_of_the_wrong_size_says_what_to_change(two_key_dataset: tuple[Path, np.ndarray]) -> None:
    root, _ = two_key_dataset
    wants = FeatureSchema(9, 2, state_keys=(("observation.state", 3), ("observation.environment_state", 6)))
    with pytest.raises(DatasetError) as caught:
        load_dataset(root, schema=wants)
    assert "observation.environment_state" in str(caught.value) and "(6,)" in str(caught.value)
    assert "state_keys" in str(caught.value)


def test_schema_state_keys_must_add_up() -> None:
    with pytest.raises(ValueError, match="add up"):
        FeatureSchema(5, 2, state_keys=(("observation.state", 3),))
    with pytest.raises(ValueError, match="observation"):
        FeatureSchema(3, 2, state_keys=(("action", 3),))


def _status_bytes(field: str) -> int:
    with open("/proc/self/status", encoding="ascii") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith(f"{field}:"))


def test_only_the_frames_the_data_names_are_kept_while_decoding(tmp_path: Path) -> None:
    """A video of 120 frames of 240x320 (28 MB decoded) read for 4 of them grows the peak resident
    memory by far less than all 120 frames take (before: by all of them)."""
    from clare.data import Episode, EpisodeDataset
    from clare.data.video import decode_at

    count, schema = 120, camera_dataset((2,), {"front": (240, 320)}).schema
    ramp = np.linspace(0, 255, 320, dtype=np.uint8)[None, None, :, None]
    frames = np.broadcast_to(ramp, (count, 240, 320, 3)).copy()
    zeros = np.zeros((count, schema.state_dim), np.float32)
    episode = Episode("push", zeros, np.zeros((count, schema.action_dim), np.float32), {"front": frames})
    root = video_dataset(EpisodeDataset(schema, [episode], 10), tmp_path / "video", codec="h264")
    video = next((root / "videos").rglob("*.mp4"))
    del frames, episode
    with open("/proc/self/clear_refs", "w") as refs:
        refs.write("5")  # reset the peak to what is resident now
    before = _status_bytes("VmRSS")
    decoded = decode_at(video, np.array([0.0, 0.5, 1.0, 1.5]), (240, 320), 0.025, "front.mp4")
    grown = _status_bytes("VmHWM") - before
    assert decoded.shape == (4, 240, 320, 3)
    assert grown < 14 << 20, grown  # all 120 frames: 28 MB
