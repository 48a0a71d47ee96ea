"""Artifact store: content-addressed blobs (checkpoints, stage tensors, uploaded datasets)."""

from __future__ import annotations

from service.core.config import Settings
from service.store.base import ArtifactNotFound, ArtifactStore, check_key, content_key, sha256_file
from service.store.local import LocalStore
from service.store.manifest import materialize, put_directory, read_manifest
from service.store.s3 import S3Store


def make_store(settings: Settings) -> ArtifactStore:
    """The store the settings name: the local directory by default, S3 when ``artifact_backend`` is s3."""
    if settings.artifact_backend == "s3":
        if not settings.s3_bucket:
            raise ValueError("artifact_backend is s3 but CLARE_S3_BUCKET is not set")
        options = {"endpoint_url": settings.s3_endpoint_url or None, "region_name": settings.s3_region}
        return S3Store(settings.s3_bucket, prefix=settings.s3_prefix, **options)
    assert settings.artifact_root is not None
    return LocalStore(settings.artifact_root)


__all__ = [
    "ArtifactNotFound",
    "ArtifactStore",
    "LocalStore",
    "S3Store",
    "check_key",
    "content_key",
    "make_store",
    "materialize",
    "put_directory",
    "read_manifest",
    "sha256_file",
]
