"""Checkpoint directories in the store: every file as its own blob, plus a JSON manifest naming them.

A directory's key is its manifest's key, so identical checkpoints share storage and one key pins a
whole version.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path, PurePosixPath

from service.store.base import ArtifactStore, check_key

MANIFEST_FORMAT = "clare.directory/1"


def put_directory(store: ArtifactStore, directory: Path) -> str:
    """Store every regular file under ``directory``; return the manifest's key."""
    directory = Path(directory)
    if not directory.is_dir():
        raise NotADirectoryError(f"{directory} is not a directory")
    files: dict[str, str] = {}
    for path in sorted(directory.rglob("*")):
        if path.is_symlink():
            raise ValueError(f"{path} is a symbolic link; checkpoints hold regular files only")
        if path.is_file():
            files[path.relative_to(directory).as_posix()] = store.put_file(path)
    manifest = {"format": MANIFEST_FORMAT, "files": files}
    return store.put_bytes(json.dumps(manifest, sort_keys=True).encode())


def read_manifest(store: ArtifactStore, key: str) -> dict[str, str]:
    manifest = json.loads(store.get(key))
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"artifact {key} is not a directory manifest")
    files = manifest["files"]
    for name, file_key in files.items():
        parts = PurePosixPath(name).parts
        if PurePosixPath(name).is_absolute() or ".." in parts:
            raise ValueError(f"manifest {key} names an unsafe path {name!r}")
        check_key(file_key)
    return files


def materialize(store: ArtifactStore, key: str, cache_root: Path) -> Path:
    """The directory of manifest ``key`` under ``cache_root/key``, written once, completely, then renamed
    into place so concurrent readers never see half a checkpoint."""
    target = Path(cache_root) / check_key(key)
    if target.is_dir():
        return target
    files = read_manifest(store, key)
    Path(cache_root).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=cache_root, prefix=".tmp-"))
    try:
        for name, file_key in files.items():
            dest = tmp / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            with store.open(file_key) as source, dest.open("wb") as out:
                shutil.copyfileobj(source, out, 1 << 20)
        try:
            os.rename(tmp, target)
        except OSError:
            if not target.is_dir():
                raise
            shutil.rmtree(tmp)  # another process materialised it first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target
