"""The artifact store: content addressing, atomic writes, directories; locally and on S3 (moto server)."""

from __future__ import annotations

import hashlib
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.core.config import Settings
from service.store import (
    ArtifactNotFound,
    ArtifactStore,
    LocalStore,
    S3Store,
    make_store,
    materialize,
    put_directory,
)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def moto_endpoint() -> Iterator[str]:
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


def _s3_client(endpoint: str):  # type: ignore[no-untyped-def]
    import boto3

    return boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id="test",
        aws_secret_access_key="test",
    )


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    if request.param == "local":
        return LocalStore(tmp_path / "artifacts")
    endpoint = request.getfixturevalue("moto_endpoint")
    client = _s3_client(endpoint)
    bucket = f"clare-{tmp_path.name.lower().replace('_', '-')[-40:]}"
    client.create_bucket(Bucket=bucket)
    return S3Store(bucket, prefix="artifacts", client=client)


def test_bytes_are_stored_under_their_sha256(store: ArtifactStore) -> None:
    data = b"stage tensors"
    key = store.put_bytes(data)
    assert key == hashlib.sha256(data).hexdigest()
    assert store.exists(key)
    assert store.get(key) == data
    with store.open(key) as handle:
        assert handle.read() == data
    assert store.put_bytes(data) == key  # idempotent


def test_files_round_trip_and_delete(store: ArtifactStore, tmp_path: Path) -> None:
    path = tmp_path / "blob.bin"
    payload = bytes(range(256)) * 5000
    path.write_bytes(payload)
    key = store.put_file(path)
    assert key == hashlib.sha256(payload).hexdigest()
    assert store.get(key) == payload
    store.delete(key)
    assert not store.exists(key)
    with pytest.raises(ArtifactNotFound):
        store.get(key)
    store.ping()


def test_keys_that_are_not_digests_are_refused(store: ArtifactStore) -> None:
    for bad in ["../../etc/passwd", "ABC", "0" * 63, "g" * 64]:
        with pytest.raises(ValueError, match="sha256"):
            store.exists(bad)


def test_directories_round_trip_through_a_manifest(store: ArtifactStore, tmp_path: Path) -> None:
    source = tmp_path / "ckpt"
    (source / "sub").mkdir(parents=True)
    (source / "config.json").write_text('{"a": 1}')
    (source / "sub" / "model.safetensors").write_bytes(b"\x00" * 1000)
    key = put_directory(store, source)
    assert put_directory(store, source) == key
    out = materialize(store, key, tmp_path / "cache")
    assert out.name == key
    assert (out / "config.json").read_text() == '{"a": 1}'
    assert (out / "sub" / "model.safetensors").read_bytes() == b"\x00" * 1000
    assert not [p for p in (tmp_path / "cache").iterdir() if p.name.startswith(".tmp")]


def test_local_write_that_fails_midway_leaves_nothing(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "artifacts")

    class Exploding:
        def __init__(self) -> None:
            self.calls = 0

        def read(self, _size: int) -> bytes:
            self.calls += 1
            if self.calls > 2:
                raise OSError("disk went away")
            return b"x" * 10

    with pytest.raises(OSError, match="disk went away"):
        store._write(Exploding())  # type: ignore[arg-type]
    files = [p for p in (tmp_path / "artifacts").rglob("*") if p.is_file()]
    assert files == []


def test_make_store_follows_the_settings(settings: Settings, moto_endpoint: str, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    assert isinstance(make_store(settings), LocalStore)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    _s3_client(moto_endpoint).create_bucket(Bucket="clare-settings")
    s3 = settings.model_copy(
        update={"artifact_backend": "s3", "s3_bucket": "clare-settings", "s3_endpoint_url": moto_endpoint}
    )
    store = make_store(s3)
    assert isinstance(store, S3Store)
    key = store.put_bytes(b"hello")
    assert _s3_client(moto_endpoint).get_object(Bucket="clare-settings", Key=key)["Body"].read() == b"hello"
    with pytest.raises(ValueError, match="CLARE_S3_BUCKET"):
        make_store(settings.model_copy(update={"artifact_backend": "s3"}))
