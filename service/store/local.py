"""The embedded artifact store: files under one directory, fanned out by the key's first bytes."""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from contextlib import AbstractContextManager
from pathlib import Path
from typing import BinaryIO

from service.store.base import ArtifactNotFound, check_key, iter_chunks


class LocalStore:
    """Each write goes to a temporary file in the same file system, then one rename publishes it,
    so a reader never sees a partial artifact and a crash leaves only a stray temp file."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).expanduser()
        self._tmp = self.root / ".tmp"
        self._tmp.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        check_key(key)
        return self.root / key[:2] / key[2:4] / key

    def put_bytes(self, data: bytes) -> str:
        return self._write(io.BytesIO(data))

    def put_file(self, path: Path) -> str:
        with Path(path).open("rb") as source:
            return self._write(source)

    def get(self, key: str) -> bytes:
        try:
            return self.path(key).read_bytes()
        except FileNotFoundError:
            raise ArtifactNotFound(key) from None

    def open(self, key: str) -> AbstractContextManager[BinaryIO]:
        try:
            return self.path(key).open("rb")
        except FileNotFoundError:
            raise ArtifactNotFound(key) from None

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def ping(self) -> None:
        if not self.root.is_dir() or not os.access(self.root, os.W_OK):
            raise OSError(f"artifact root {self.root} is not a writable directory")

    def _write(self, source: BinaryIO) -> str:
        digest = hashlib.sha256()
        with tempfile.NamedTemporaryFile(dir=self._tmp, delete=False) as tmp:
            tmp_path = Path(tmp.name)
            try:
                for chunk in iter_chunks(source):
                    digest.update(chunk)
                    tmp.write(chunk)
                tmp.flush()
                os.fsync(tmp.fileno())
            except BaseException:
                tmp_path.unlink(missing_ok=True)
                raise
        key = digest.hexdigest()
        target = self.path(key)
        if target.exists():
            tmp_path.unlink()
            return key
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp_path, target)
        return key
