from __future__ import annotations

import hashlib
import shutil
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from clare.data import DatasetError, Episode, EpisodeDataset, FeatureSchema, load_dataset
from clare.data.archive import ArchiveLimits
from clare.data.hdf5 import write_hdf5
from clare.data.lerobot import write_lerobot
from clare.data.loading import check_schema, dataset_sha256, file_sha256

SCHEMA = FeatureSchema(state_dim=3, action_dim=2, cameras={"front": (8, 8)})


def tiny_dataset(seed: int = 0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    episodes = [
        Episode(
            task=f"task {i}",
            state=rng.normal(size=(n, 3)).astype(np.float32),
            action=rng.normal(size=(n, 2)).astype(np.float32),
            images={"front": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)},
        )
        for i, n in enumerate((3, 4))
    ]
    return EpisodeDataset(schema=SCHEMA, episodes=episodes, fps=10)


def _same(a: EpisodeDataset, b: EpisodeDataset) -> None:
    assert a.schema == b.schema
    assert [e.task for e in a.episodes] == [e.task for e in b.episodes]
    for x, y in zip(a.episodes, b.episodes, strict=True):
        np.testing.assert_array_equal(x.state, y.state)
        np.testing.assert_array_equal(x.action, y.action)
        np.testing.assert_array_equal(x.images["front"], y.images["front"])


def _tar(source: Path, archive: Path, arcname: str) -> Path:
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(source, arcname=arcname)
    return archive


def _zip(source: Path, archive: Path, prefix: str = "") -> Path:
    with zipfile.ZipFile(archive, "w") as zf:
        for path in sorted(source.rglob("*")):
            if path.is_file():
                zf.write(path, prefix + path.relative_to(source).as_posix())
    return archive


@pytest.fixture
def lerobot_dir(tmp_path: Path) -> Path:
    return write_lerobot(tiny_dataset(), tmp_path / "lerobot")


def test_loads_a_directory_an_hdf5_file_and_archives(tmp_path: Path, lerobot_dir: Path) -> None:
    original = tiny_dataset()
    _same(load_dataset(lerobot_dir), original)
    _same(load_dataset(write_hdf5(original, tmp_path / "demos.h5")), original)
    # one top-level folder, as `tar czf upload.tgz mydataset/` makes
    _same(load_dataset(_tar(lerobot_dir, tmp_path / "up.tgz", "mydataset")), original)
    # content at the top level
    _same(load_dataset(_zip(lerobot_dir, tmp_path / "up.zip")), original)
    hdf5_zip = tmp_path / "demos.zip"
    with zipfile.ZipFile(hdf5_zip, "w") as zf:
        zf.write(tmp_path / "demos.h5", "demos.h5")
    _same(load_dataset(hdf5_zip), original)


def test_archive_extraction_is_cleaned_up(tmp_path: Path, lerobot_dir: Path) -> None:
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    archive = _tar(lerobot_dir, tmp_path / "up.tar.gz", "mydataset")
    assert len(load_dataset(archive, workdir=scratch).episodes) == 2
    assert not any(scratch.iterdir())
    with zipfile.ZipFile(tmp_path / "bad.zip", "w") as zf:
        zf.writestr("mydataset/meta/info.json", "{broken")
    with pytest.raises(DatasetError):
        load_dataset(tmp_path / "bad.zip", workdir=scratch)
    assert not any(scratch.iterdir())


def test_directory_without_info_json(tmp_path: Path) -> None:
    (tmp_path / "notes").mkdir()
    with pytest.raises(DatasetError) as caught:
        load_dataset(tmp_path / "notes")
    assert caught.value.code == "corrupt_file"
    assert "meta/info.json" in str(caught.value)


def test_archive_without_a_dataset(tmp_path: Path) -> None:
    archive = tmp_path / "odd.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("a/readme.txt", "hello")
        zf.writestr("b/readme.txt", "hello")
    with pytest.raises(DatasetError) as caught:
        load_dataset(archive)
    assert caught.value.code == "corrupt_file"
    assert "neither a LeRobot v3 dataset" in str(caught.value)


def test_unsafe_archive_is_rejected(tmp_path: Path, lerobot_dir: Path) -> None:
    archive = tmp_path / "evil.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(lerobot_dir, arcname="mydataset")
        link = tarfile.TarInfo("mydataset/data/chunk-000/evil.parquet")
        link.type = tarfile.SYMTYPE
        link.linkname = "/etc/passwd"
        tar.addfile(link)
    with pytest.raises(DatasetError) as caught:
        load_dataset(archive)
    assert caught.value.code == "unsafe_archive"
    assert "evil.parquet" in str(caught.value)


def test_archive_limits_are_passed_through(tmp_path: Path, lerobot_dir: Path) -> None:
    archive = _zip(lerobot_dir, tmp_path / "up.zip")
    with pytest.raises(DatasetError) as caught:
        load_dataset(archive, limits=ArchiveLimits(max_members=2))
    assert caught.value.code == "too_large"


def test_missing_path_and_unknown_file_type(tmp_path: Path) -> None:
    for path, fragment in ((tmp_path / "absent.zip", "does not exist"), (tmp_path / "notes.txt", "neither")):
        if fragment == "neither":
            path.write_text("plain text")
        with pytest.raises(DatasetError) as caught:
            load_dataset(path)
        assert caught.value.code == "corrupt_file"
        assert fragment in str(caught.value)


@pytest.mark.parametrize(
    "policy_schema,fragments",
    [
        (FeatureSchema(4, 2, {"front": (8, 8)}), ("observation.state", "(4,)", "(3,)")),
        (FeatureSchema(3, 7, {"front": (8, 8)}), ("action", "(7,)", "(2,)")),
        (FeatureSchema(3, 2, {"front": (8, 8), "wrist": (8, 8)}), ("observation.images.wrist", "expects")),
        (FeatureSchema(3, 2, {"front": (16, 16)}), ("observation.images.front", "(16, 16, 3)", "(8, 8, 3)")),
    ],
)
def test_schema_mismatch_names_the_feature(
    lerobot_dir: Path, policy_schema: FeatureSchema, fragments: tuple[str, ...]
) -> None:
    with pytest.raises(DatasetError) as caught:
        load_dataset(lerobot_dir, schema=policy_schema)
    assert caught.value.code == "schema_mismatch"
    for fragment in fragments:
        assert fragment in str(caught.value), (fragment, str(caught.value))


def test_a_camera_the_policy_does_not_use_is_reported_not_refused(lerobot_dir: Path, tmp_path: Path) -> None:
    state_only = FeatureSchema(3, 2)
    for source in (lerobot_dir, _hdf5(tmp_path)):
        loaded = load_dataset(source, schema=state_only)
        assert loaded.schema == state_only
        assert all(not episode.images for episode in loaded.episodes)
        assert loaded.ignored == {"observation.images.front": "a camera the policy does not use"}


def _hdf5(tmp_path: Path) -> Path:
    path = tmp_path / "demo.hdf5"
    write_hdf5(tiny_dataset(), path)
    return path


def test_matching_schema_passes(lerobot_dir: Path) -> None:
    check_schema(SCHEMA, FeatureSchema(3, 2, {"front": (8, 8)}))
    assert load_dataset(lerobot_dir, schema=SCHEMA).schema == SCHEMA


def test_hashes(tmp_path: Path, lerobot_dir: Path) -> None:
    tarball = _tar(lerobot_dir, tmp_path / "up.tgz", "mydataset")
    assert file_sha256(tarball) == hashlib.sha256(tarball.read_bytes()).hexdigest()
    copy = tmp_path / "copy.tgz"
    shutil.copy(tarball, copy)
    assert file_sha256(copy) == file_sha256(tarball)
    zipped = _zip(lerobot_dir, tmp_path / "up.zip")
    assert file_sha256(zipped) != file_sha256(tarball)
    # the content hash ignores the container: the same demonstrations hash alike
    assert dataset_sha256(load_dataset(zipped)) == dataset_sha256(load_dataset(tarball))
    assert dataset_sha256(load_dataset(tarball)) == dataset_sha256(tiny_dataset())
    changed = tiny_dataset()
    changed.episodes[1].action[0, 0] += 1e-3
    assert dataset_sha256(changed) != dataset_sha256(tiny_dataset())
    renamed = tiny_dataset()
    renamed.episodes[0].task = "another task"
    assert dataset_sha256(renamed) != dataset_sha256(tiny_dataset())
