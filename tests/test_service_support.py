"""Shared pieces of the service tests: an app with one key per role, tiny policies, dataset files.

Holds fixtures and helpers only; the tests that use them live in the other test_service_* files."""

from __future__ import annotations

import atexit
import io
import shutil
import tarfile
import tempfile
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.data.hdf5 import write_hdf5
from clare.data.lerobot import write_lerobot
from clare_client.protocol import Role
from service.app import create_app
from service.core.config import Settings
from service.jobs.queue import InProcessQueue
from service.registry import migrate
from service.registry.keys import create_api_key
from service.registry.session import session_scope

STATE_SCHEMA = FeatureSchema(state_dim=4, action_dim=2)
CAMERA_SCHEMA = FeatureSchema(state_dim=4, action_dim=2, cameras={"front": (8, 8)})
# Small enough that creating a policy and acting take milliseconds on a CPU.
TINY = {
    "dim": 32,
    "num_layers": 1,
    "num_heads": 2,
    "text_encoder": "hashed",
    "text_dim": 16,
    "cnn_channels": [8, 16],
    "num_inference_steps": 3,
}


@dataclass
class Api:
    client: TestClient
    app: FastAPI
    settings: Settings
    queue: InProcessQueue
    keys: dict[str, str] = field(default_factory=dict)

    def auth(self, role: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[role]}"}

    def request(self, method: str, path: str, role: str = "admin", **kwargs: Any) -> Any:
        headers = {**self.auth(role), **kwargs.pop("headers", {})}
        return self.client.request(method, path, headers=headers, **kwargs)

    @property
    def store(self) -> Any:
        return self.app.state.services.store

    def create_policy(self, name: str = "arm", schema: FeatureSchema = STATE_SCHEMA, **extra: Any) -> Any:
        body = {
            "name": name,
            "feature_schema": schema.to_dict(),
            "preset": "tiny",
            "overrides": TINY,
            **extra,
        }
        response = self.request("POST", "/v1/policies", json=body)
        assert response.status_code == 201, response.text
        return response.json()

    def wait_served(self, policy: str, version: int, timeout_s: float = 60.0) -> None:
        """Until this app serves ``version`` of ``policy``: its refresher loads a published version and
        swaps it in within the refresh interval, without an act; an act before that gets the old one."""
        pool = self.app.state.services.pool
        holder = pool.holder(pool.info(policy, fresh=True).id)
        deadline = time.monotonic() + timeout_s
        while holder.current is None or holder.current.version < version:
            assert time.monotonic() < deadline, f"{policy!r} version {version} not served after {timeout_s} s"
            time.sleep(0.05)

    def upload(self, policy: str, path: Path, role: str = "operator", name: str | None = None) -> Any:
        with path.open("rb") as handle:
            return self.request(
                "POST",
                f"/v1/policies/{policy}/datasets",
                role=role,
                files={"file": (name or path.name, handle)},
            )


_SQLITE_TEMPLATE: list[Path] = []


def _migrated_sqlite(url: str) -> bool:
    """Copy a registry migrated once per test session into place (migrating each test's database costs
    more than the test); False for other databases, which the app migrates itself."""
    prefix = "sqlite:///"
    if not url.startswith(prefix):
        return False
    if not _SQLITE_TEMPLATE:
        directory = tempfile.mkdtemp(prefix="clare-registry-")
        atexit.register(shutil.rmtree, directory, True)
        template = Path(directory) / "registry.db"
        migrate.upgrade(f"{prefix}{template}")
        _SQLITE_TEMPLATE.append(template)
    target = Path(url[len(prefix) :])
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_SQLITE_TEMPLATE[0], target)
    return True


def make_api(settings: Settings, queue: Any = None) -> Iterator[Api]:
    """The app with one key per role; jobs go to ``queue`` (in memory by default)."""
    queue = InProcessQueue() if queue is None else queue
    app = create_app(settings, queue=queue, migrate_db=not _migrated_sqlite(settings.database_url))
    api = Api(TestClient(app, base_url="http://localhost"), app, settings, queue)
    with session_scope(settings.database_url) as session:
        for role in Role:
            api.keys[role.value] = create_api_key(session, role, f"test-{role.value}")[1]
    with api.client:
        yield api


@pytest.fixture(name="api")
def api_fixture(settings: Settings) -> Iterator[Api]:
    """The app on SQLite."""
    yield from make_api(settings)


@pytest.fixture(name="any_db_api", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def any_db_api_fixture(request: pytest.FixtureRequest, settings: Settings) -> Iterator[Api]:
    """The app on SQLite, and (marked postgres) on PostgreSQL."""
    if request.param == "postgres":
        settings = settings.model_copy(update={"database_url": request.getfixturevalue("postgres_url")})
    yield from make_api(settings)


def episodes(
    schema: FeatureSchema, count: int = 2, length: int = 6, task: str = "push the block", seed: int = 0
) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(count):
        images = {
            cam: rng.integers(0, 256, size=(length, h, w, 3), dtype=np.uint8)
            for cam, (h, w) in schema.cameras.items()
        }
        eps.append(
            Episode(
                task=task,
                state=rng.normal(size=(length, schema.state_dim)).astype(np.float32),
                action=rng.normal(size=(length, schema.action_dim)).astype(np.float32),
                images=images,
            )
        )
    return EpisodeDataset(schema, eps, fps=10)


def lerobot_archive(dataset: EpisodeDataset, directory: Path, suffix: str = ".tar.gz") -> Path:
    root = write_lerobot(dataset, directory / "lerobot")
    path = directory / f"dataset{suffix}"
    if suffix == ".zip":
        with zipfile.ZipFile(path, "w") as archive:
            for file in sorted(root.rglob("*")):
                if file.is_file():
                    archive.write(file, file.relative_to(root).as_posix())
    else:
        mode = "w:gz" if suffix.endswith("gz") else "w"
        with tarfile.open(path, mode) as archive:
            archive.add(root, arcname="lerobot")
    return path


def hdf5_file(dataset: EpisodeDataset, directory: Path) -> Path:
    return write_hdf5(dataset, directory / "demos.hdf5")


def tar_with(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> Path:
    with tarfile.open(path, "w") as archive:
        for info, data in members:
            archive.addfile(info, io.BytesIO(data) if data is not None else None)
    return path


def stored_files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def post_scope(path: str, headers: list[tuple[bytes, bytes]]) -> dict[str, Any]:
    """The ASGI scope of a POST to ``path`` on localhost with ``headers`` beside the host, for tests
    that drive the app's ASGI callable directly (to control what the body's receive calls return)."""
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "root_path": "",
        "query_string": b"",
        "headers": [(b"host", b"localhost"), *headers],
        "client": ("127.0.0.1", 1),
        "server": ("localhost", 80),
    }
