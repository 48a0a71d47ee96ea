"""Export archives' directory format: a whole version in one directory (packed by the caller as one
archive): ``base/``, ``stages/1..n/``, anything else the caller put there (the service adds the stages'
datasets), and ``export.json`` with the version, the caller's metadata and the sha256 of every file, so
a reader detects a damaged archive before it loads a tensor.

Files and hashes only, torch-free: the service writes an export without loading the model;
``clare.continual.checkpoint.read_export`` checks one with ``check_export`` and then loads it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from clare.continual.errors import CheckpointError

EXPORT_NAME = "export.json"
EXPORT_FORMAT = "clare-export/1"


def write_export(
    base_dir: str | Path, stage_dirs: Sequence[str | Path], directory: str | Path, metadata: dict[str, Any]
) -> Path:
    """Copy version n (``base_dir`` plus ``stage_dirs``) into ``directory`` (which may already hold
    other files of the export) and write its ``export.json`` listing every file with its sha256."""
    directory = Path(directory)
    shutil.copytree(base_dir, directory / "base")
    for index, stage_dir in enumerate(stage_dirs, start=1):
        shutil.copytree(stage_dir, directory / "stages" / str(index))
    files = {}
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.name != EXPORT_NAME:
            files[path.relative_to(directory).as_posix()] = _file_sha256(path)
    manifest = {"format": EXPORT_FORMAT, "version": len(stage_dirs), "metadata": metadata, "files": files}
    (directory / EXPORT_NAME).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return directory


def check_export(directory: Path) -> dict[str, Any]:
    """The ``export.json`` of the export at ``directory`` once every file it lists is there with its
    recorded sha256; CheckpointError when the manifest is not one or a file is missing or altered."""
    path = directory / EXPORT_NAME
    if not path.is_file():
        raise CheckpointError(f"not a CLARE export: {EXPORT_NAME} is missing")
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{EXPORT_NAME} is not valid JSON: {error}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != EXPORT_FORMAT:
        raise CheckpointError(f"{EXPORT_NAME} is not a {EXPORT_FORMAT} manifest")
    version = manifest.get("version")
    files = manifest.get("files")
    if not isinstance(version, int) or version < 0 or not isinstance(files, dict):
        raise CheckpointError(f"{EXPORT_NAME} has no valid 'version' and 'files'")
    for name, digest in files.items():
        path = directory / name
        if ".." in Path(name).parts or not path.is_file():
            raise CheckpointError(f"the export lacks {name}")
        if _file_sha256(path) != digest:
            raise CheckpointError(f"{name} differs from what the export recorded")
    return manifest


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        while block := file.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()
