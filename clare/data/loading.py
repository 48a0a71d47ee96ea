"""One entry point for every accepted dataset form, plus the checks and hashes an upload needs.

``load_dataset`` takes a LeRobot v3 directory, an HDF5 file or an archive of either; the result
is always a validated EpisodeDataset, optionally checked against the schema a policy was built for.
Given that schema, only what the policy uses is read (its state keys, its cameras); everything else
the file holds is listed in the dataset's ``ignored`` map.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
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


@dataclass(frozen=True)
class _Wanted:
    """What to read: the state keys (None: observation.state) and cameras (None: all)."""

    state_keys: Sequence[str] | None
    cameras: Sequence[str] | None
    progress: bool
    limits: ArchiveLimits


def load_dataset(
    path: Path,
    schema: FeatureSchema | None = None,
    *,
    state_keys: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    limits: ArchiveLimits | None = None,
    progress: bool = False,
    workdir: Path | None = None,
) -> EpisodeDataset:
    """Read, validate and (given ``schema``) schema-check the dataset at ``path``.

    ``schema``, a policy's, decides what is read: its state keys and its cameras. Without one,
    ``state_keys`` (default ``observation.state``) and ``cameras`` (default all; ``()`` reads none,
    so no video is decoded) do. ``limits`` bound what an archive unpacks to and what a file's
    declared shapes may make the reader load (an HDF5 file by the same ratio to its size). Archives
    are extracted with :func:`safe_extract` into a temporary directory under ``workdir`` (the
    system's temporary directory by default) that is removed afterwards; their content may sit at
    the top level or inside one top-level folder.
    """
    if schema is not None:
        state_keys, cameras = schema.state_key_names, schema.camera_names
    wanted = _Wanted(state_keys, cameras, progress, limits or ArchiveLimits())
    path = Path(path)
    if not path.exists():
        raise DatasetError("corrupt_file", f"{path} does not exist")
    if path.is_dir():
        dataset = _load_directory(path, wanted)
    elif path.name.lower().endswith(HDF5_SUFFIXES):
        dataset = _read_hdf5(path, wanted)
    elif archive_kind(path) is not None:
        with tempfile.TemporaryDirectory(prefix="clare-dataset-", dir=workdir) as scratch:
            root = safe_extract(path, Path(scratch) / "content", limits)
            dataset = _load_extracted(root, wanted)
    else:
        raise DatasetError(
            "corrupt_file",
            f"{path.name} is neither a LeRobot v3 directory, an .hdf5/.h5 file "
            "nor a .tar/.tar.gz/.zip archive",
        )
    if schema is not None:
        check_schema(dataset.schema, schema)
    return dataset


def _read_lerobot(root: Path, wanted: _Wanted) -> EpisodeDataset:
    return read_lerobot(
        root,
        state_keys=wanted.state_keys,
        cameras=wanted.cameras,
        progress=wanted.progress,
        max_bytes=wanted.limits.max_total_bytes,
    )


def _read_hdf5(path: Path, wanted: _Wanted) -> EpisodeDataset:
    """HDF5 files have one state; cameras not wanted are dropped after reading and reported."""
    if wanted.state_keys and list(wanted.state_keys) != [STATE]:
        raise DatasetError(
            "schema_mismatch",
            f"the state is built from {list(wanted.state_keys)}, but an HDF5 file has only {STATE!r}; "
            "upload a LeRobot v3 dataset with those keys",
        )
    limits = wanted.limits
    dataset = read_hdf5(
        path,
        progress=wanted.progress,
        max_bytes=limits.max_total_bytes,
        max_ratio=limits.max_ratio,
        ratio_grace_bytes=limits.ratio_grace_bytes,
    )
    if wanted.cameras is None:
        return dataset
    keep = set(wanted.cameras)
    dropped = [cam for cam in dataset.schema.camera_names if cam not in keep]
    if not dropped:
        return dataset
    cameras = {cam: size for cam, size in dataset.schema.cameras.items() if cam in keep}
    schema = replace(dataset.schema, cameras=cameras)
    episodes = [replace(e, images={c: a for c, a in e.images.items() if c in keep}) for e in dataset.episodes]
    ignored = {schema.image_key(cam): "a camera the policy does not use" for cam in dropped}
    return EpisodeDataset(schema, episodes, dataset.fps, {**dataset.ignored, **ignored})


def _load_directory(root: Path, wanted: _Wanted) -> EpisodeDataset:
    if not (root / INFO_PATH).is_file():
        raise DatasetError("corrupt_file", f"{root.name}/{INFO_PATH} is missing: not a LeRobot v3 dataset")
    return _read_lerobot(root, wanted)


def _load_extracted(root: Path, wanted: _Wanted) -> EpisodeDataset:
    entries = [entry for entry in root.iterdir() if not entry.name.startswith(".")]
    if not (root / INFO_PATH).is_file() and len(entries) == 1 and entries[0].is_dir():
        root = entries[0]
        entries = [entry for entry in root.iterdir() if not entry.name.startswith(".")]
    if (root / INFO_PATH).is_file():
        return _read_lerobot(root, wanted)
    hdf5 = [entry for entry in entries if entry.is_file() and entry.name.lower().endswith(HDF5_SUFFIXES)]
    if len(hdf5) == 1 and len(entries) == 1:
        return _read_hdf5(hdf5[0], wanted)
    raise DatasetError(
        "corrupt_file",
        f"the archive holds neither a LeRobot v3 dataset ({INFO_PATH}) nor a single HDF5 file, "
        "at its top level or in one top-level folder",
    )


def check_schema(found: FeatureSchema, expected: FeatureSchema) -> None:
    """Raise DatasetError("schema_mismatch") naming the first feature where the dataset (``found``)
    differs from the policy (``expected``), and what to change. Cameras the dataset has beyond the
    policy's are not a mismatch: readers skip them and list them as ignored."""
    found_keys = dict(found.state_keys)
    sums = f"the policy's state is {expected.describe_state()}, the dataset's {found.describe_state()}"
    for key, want in expected.state_keys:
        got = found_keys.get(key)
        if got is None:
            raise DatasetError("schema_mismatch", f"{key}: {sums}; upload a dataset with {key!r}")
        if want != got:
            raise DatasetError(
                "schema_mismatch",
                f"{key}: the policy expects shape ({want},), the dataset has ({got},) ({sums}); upload "
                "data of that size, or create a policy for this robot (feature_schema.state_keys)",
            )
    if found.state_key_names != expected.state_key_names:
        raise DatasetError("schema_mismatch", f"{sums}: the keys must come in the policy's order")
    if expected.action_dim != found.action_dim:
        raise DatasetError(
            "schema_mismatch",
            f"{ACTION}: the policy expects shape ({expected.action_dim},), the dataset has "
            f"({found.action_dim},); actions must have the policy's size (a different robot needs its "
            "own policy)",
        )
    for cam in expected.camera_names:
        key = expected.image_key(cam)
        if cam not in found.cameras:
            present = [found.image_key(c) for c in found.camera_names]
            raise DatasetError(
                "schema_mismatch",
                f"{key}: the policy expects this camera, the dataset has {present}; record it, or "
                "use a policy without it",
            )
        want_hw, got_hw = expected.cameras[cam], found.cameras[cam]
        if tuple(want_hw) != tuple(got_hw):
            raise DatasetError(
                "schema_mismatch",
                f"{key}: the policy expects shape {(*want_hw, 3)}, the dataset has {(*got_hw, 3)}; "
                "resize the images to the policy's size",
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
