"""Receiving uploaded files: into the caller's scratch directory, under a name that cannot escape it,
hashed on the way in."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from fastapi import UploadFile

CHUNK = 1 << 20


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
