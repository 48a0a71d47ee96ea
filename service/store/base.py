"""The artifact store interface: immutable blobs addressed by the sha256 of their content."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import BinaryIO, Protocol

_KEY = re.compile(r"^[0-9a-f]{64}$")
CHUNK = 1 << 20


class ArtifactNotFound(KeyError):
    """No artifact is stored under this key."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:
        return f"artifact {self.key} is not in the store"


def check_key(key: str) -> str:
    """Reject anything but a lowercase sha256 hex digest, so a key can never name a path outside the store."""
    if not isinstance(key, str) or not _KEY.match(key):
        raise ValueError(f"artifact key must be a sha256 hex digest, got {key!r}")
    return key


def content_key(data: bytes) -> str:
    """The key every store files ``data`` under, known before it is written."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def iter_chunks(handle: BinaryIO) -> Iterator[bytes]:
    yield from iter(lambda: handle.read(CHUNK), b"")


class ArtifactStore(Protocol):
    """Writes are atomic and idempotent: the same content always lands under the same key."""

    def put_bytes(self, data: bytes) -> str: ...

    def put_file(self, path: Path) -> str: ...

    def get(self, key: str) -> bytes: ...

    def open(self, key: str) -> AbstractContextManager[BinaryIO]: ...

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None: ...

    def ping(self) -> None:
        """Raise when the store cannot be reached (used by /readyz)."""
        ...
