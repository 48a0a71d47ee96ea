"""Receiving uploaded files: into the caller's scratch directory, under a name that cannot escape it,
hashed on the way in; and reading an uploaded dataset within bounds the upload limit sets.

A dataset may decode to at most the upload limit (``max_upload_bytes``), checked from what its
files declare before anything is decoded, and is read in a child process that may allocate at most
twice that limit beyond its interpreter: whatever a file holds, an upload grows the memory of the
machine by at most about twice the upload limit, and never that of the API process. At most
``MAX_READERS`` such processes run at once per API process; further uploads wait their turn.
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import UploadFile

from clare.data.archive import ArchiveLimits, archive_kind
from clare.data.isolated import DatasetSummary, summarize_isolated
from clare.data.schema import FeatureSchema
from service.core.config import Settings
from service.core.errors import ApiError

CHUNK = 1 << 20
HDF5_SUFFIXES = (".hdf5", ".h5")
MAX_ARCHIVE_MEMBERS = 10_000
READER_HEADROOM_BYTES = 256 << 20  # what reading allocates beside the data: codecs, buffers, imports
MAX_READERS = 2
_readers = threading.BoundedSemaphore(MAX_READERS)


def dataset_format(filename: str) -> str:
    """``hdf5`` or ``lerobot`` (an archive) by the file's name; 415 for anything else."""
    name = filename.lower()
    if name.endswith(HDF5_SUFFIXES):
        return "hdf5"
    if archive_kind(Path(name)) is not None:
        return "lerobot"
    raise ApiError(
        415,
        "unsupported_format",
        f"{filename!r}: upload a LeRobot v3 dataset as .tar, .tar.gz or .zip, or an .hdf5 file",
    )


@dataclass(frozen=True)
class Received:
    path: Path
    sha256: str
    size: int


def safe_name(filename: str) -> str:
    """The upload's base name, reduced to characters that name one file inside a directory."""
    base = re.sub(r"[^A-Za-z0-9._-]", "_", Path(filename.replace("\\", "/")).name).lstrip(".")
    return base[-200:] or "upload"


def receive(upload: UploadFile, directory: Path) -> Received:
    """Copy the upload into ``directory`` (which the caller removes afterwards, success or not)."""
    path = directory / safe_name(upload.filename or "upload")
    digest, size = hashlib.sha256(), 0
    with path.open("wb") as out:
        for chunk in iter(lambda: upload.file.read(CHUNK), b""):
            digest.update(chunk)
            size += len(chunk)
            out.write(chunk)
    return Received(path, digest.hexdigest(), size)


def json_form_object(field: str, text: str) -> dict[str, Any]:
    """A multipart field holding a JSON object; anything else, however hostile, is a 422 naming it."""
    try:
        value = json.loads(text)
    except RecursionError as error:
        raise ApiError(422, "validation_error", f"{field} is nested too deeply") from error
    except ValueError as error:  # JSONDecodeError, and integers past Python's digit limit
        raise ApiError(422, "validation_error", f"{field} is not JSON: {str(error)[:200]}") from error
    if not isinstance(value, dict):
        raise ApiError(422, "validation_error", f"{field} must be a JSON object")
    return value


def read_limits(settings: Settings) -> ArchiveLimits:
    """What an uploaded dataset may unpack and decode to: the upload limit, in members a bounded
    number."""
    return ArchiveLimits(max_members=MAX_ARCHIVE_MEMBERS, max_total_bytes=settings.max_upload_bytes)


def read_dataset(path: Path, schema: FeatureSchema, settings: Settings, scratch: Path) -> DatasetSummary:
    """Validate the uploaded dataset at ``path`` completely against ``schema``, in a child process
    bounded as the module says; DatasetError naming what is wrong or too large."""
    with _readers:
        return summarize_isolated(
            path,
            schema,
            limits=read_limits(settings),
            memory_bytes=2 * settings.max_upload_bytes + READER_HEADROOM_BYTES,
            timeout_s=settings.upload_read_timeout_s,
            workdir=scratch,
        )
