"""The production artifact store on any S3-compatible service (AWS S3, MinIO, moto in the tests)."""

from __future__ import annotations

import io
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, BinaryIO

from service.store.base import ArtifactNotFound, check_key, content_key, sha256_file


class S3Store:
    """One object per artifact under ``prefix``; a single put_object is atomic on S3, so readers see
    the whole object or none of it."""

    def __init__(self, bucket: str, *, prefix: str = "", client: Any = None, **client_options: Any) -> None:
        import boto3

        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        self.client = client if client is not None else boto3.client("s3", **client_options)

    def object_key(self, key: str) -> str:
        return f"{self.prefix}{check_key(key)}"

    def put_bytes(self, data: bytes) -> str:
        key = content_key(data)
        if not self.exists(key):
            self.client.put_object(Bucket=self.bucket, Key=self.object_key(key), Body=data)
        return key

    def put_file(self, path: Path) -> str:
        key = sha256_file(Path(path))
        if not self.exists(key):
            with Path(path).open("rb") as body:
                self.client.put_object(Bucket=self.bucket, Key=self.object_key(key), Body=body)
        return key

    def get(self, key: str) -> bytes:
        with self.open(key) as body:
            return body.read()

    def open(self, key: str) -> AbstractContextManager[BinaryIO]:
        try:
            response = self.client.get_object(Bucket=self.bucket, Key=self.object_key(key))
        except self.client.exceptions.NoSuchKey:
            raise ArtifactNotFound(key) from None
        return _Body(response["Body"])

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self.object_key(key))
        except ClientError as error:
            if error.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return False
            raise
        return True

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self.object_key(key))

    def ping(self) -> None:
        self.client.head_bucket(Bucket=self.bucket)


class _Body(io.RawIOBase):
    """A botocore streaming body as a readable binary file."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        data = self._stream.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)

    def close(self) -> None:
        self._stream.close()
        super().close()
