"""One entry point for every accepted dataset form, plus the checks and hashes an upload needs.

``load_dataset`` takes a LeRobot v3 directory, an HDF5 file or an archive of either; the result
is always a validated EpisodeDataset, optionally checked against the schema a policy was built for.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

import numpy as np

from clare.data.archive import ArchiveLimits, archive_kind, safe_extract
from clare.data.episodes import EpisodeDataset
from clare.data.errors import DatasetError
from clare.data.hdf5 import read_hdf5
from clare.data.lerobot import INFO_PATH, read_lerobot
from clare.data.schema import ACTION, STATE, FeatureSchema

HDF5_SUFFIXES = (".hdf5", ".h5")
_BLOCK = 1 << 20


def load_dataset(
    path: Path,
    schema: FeatureSchema | None = None,
    *,
    limits: ArchiveLimits | None = None,
    progress: bool = False,
    workdir: Path | None = None,
) -> EpisodeDataset:
    """Read, validate and (given ``schema``) schema-check the dataset at ``path``.

    Archives are extracted with :func:`safe_extract` into a temporary directory under ``workdir``
    (the system's temporary directory by default) that is removed afterwards; their content may sit
    at the top level or inside one top-level folder.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError("corrupt_file", f"{path} does not exist")
    if path.is_dir():
        dataset = _load_directory(path, progress)
    elif path.name.lower().endswith(HDF5_SUFFIXES):
        dataset = read_hdf5(path, progress=progress)
    elif archive_kind(path) is not None:
        with tempfile.TemporaryDirectory(prefix="clare-dataset-", dir=workdir) as scratch:
            root = safe_extract(path, Path(scratch) / "content", limits)
            dataset = _load_extracted(root, progress)
    else:
        raise DatasetError(
            "corrupt_file",
            f"{path.name} is neither a LeRobot v3 directory, an .hdf5/.h5 file "
            "nor a .tar/.tar.gz/.zip archive",
        )
    if schema is not None:
        check_schema(dataset.schema, schema)
    return dataset


def _load_directory(root: Path, progress: bool) -> EpisodeDataset:
    if not (root / INFO_PATH).is_file():
        raise DatasetError("corrupt_file", f"{root.name}/{INFO_PATH} is missing: not a LeRobot v3 dataset")
    return read_lerobot(root, progress=progress)


def _load_extracted(root: Path, progress: bool) -> EpisodeDataset:
    entries = [entry for entry in root.iterdir() if not entry.name.startswith(".")]
    if not (root / INFO_PATH).is_file() and len(entries) == 1 and entries[0].is_dir():
        root = entries[0]
        entries = [entry for entry in root.iterdir() if not entry.name.startswith(".")]
    if (root / INFO_PATH).is_file():
        return read_lerobot(root, progress=progress)
    hdf5 = [entry for entry in entries if entry.is_file() and entry.name.lower().endswith(HDF5_SUFFIXES)]
    if len(hdf5) == 1 and len(entries) == 1:
        return read_hdf5(hdf5[0], progress=progress)
    raise DatasetError(
        "corrupt_file",
        f"the archive holds neither a LeRobot v3 dataset ({INFO_PATH}) nor a single HDF5 file, "
        "at its top level or in one top-level folder",
    )


def check_schema(found: FeatureSchema, expected: FeatureSchema) -> None:
    """Raise DatasetError("schema_mismatch") naming the first feature where the two schemas differ."""
    for name, want, got in (
        (STATE, expected.state_dim, found.state_dim),
        (ACTION, expected.action_dim, found.action_dim),
    ):
        if want != got:
            raise DatasetError(
                "schema_mismatch", f"{name}: the policy expects shape ({want},), the dataset has ({got},)"
            )
    for cam in expected.camera_names:
        key = expected.image_key(cam)
        if cam not in found.cameras:
            present = [found.image_key(c) for c in found.camera_names]
            raise DatasetError(
                "schema_mismatch", f"{key}: the policy expects this camera, the dataset has {present}"
            )
        want_hw, got_hw = expected.cameras[cam], found.cameras[cam]
        if tuple(want_hw) != tuple(got_hw):
            raise DatasetError(
                "schema_mismatch",
                f"{key}: the policy expects shape {(*want_hw, 3)}, the dataset has {(*got_hw, 3)}",
            )
    extra = [found.image_key(cam) for cam in found.camera_names if cam not in expected.cameras]
    if extra:
        raise DatasetError(
            "schema_mismatch", f"{extra[0]}: the dataset has this camera, the policy does not use it"
        )


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in blocks: how an upload is recognised as a duplicate."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while block := file.read(_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def dataset_sha256(dataset: EpisodeDataset) -> str:
    """Hex sha256 of a dataset's content (schema, fps, tasks and arrays), independent of file layout.

    The same demonstrations uploaded as a LeRobot tarball and as a zip give the same hash.
    """
    digest = hashlib.sha256()
    digest.update(repr((sorted(dataset.schema.to_dict().items()), dataset.fps)).encode())
    for episode in dataset.episodes:
        digest.update(episode.task.encode("utf-8") + b"\x00")
        arrays = [episode.state, episode.action, *(episode.images[c] for c in dataset.schema.camera_names)]
        for array in arrays:
            digest.update(repr((array.shape, array.dtype.str)).encode())
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()
