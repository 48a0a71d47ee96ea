"""Real servers for fault-injection tests: a private Redis the test may restart, a TCP proxy that cuts
the way to PostgreSQL and gives it back, worker processes, and the check that the store holds no blob
the registry does not name.

Holds helpers only; the tests live in tests/test_fault_injection.py. Nothing here touches a server
another test may share: the Redis is this test's own process, and an outage is the proxy's, not the
database's.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from sqlalchemy import select

from service.core.config import Settings
from service.registry.models import Dataset, Policy, Stage
from service.registry.session import session_scope
from service.store import ArtifactStore
from service.store.manifest import read_manifest

REDIS_SERVER = shutil.which("redis-server")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_port(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on port {port} after {timeout_s} s")


class PrivateRedis:
    """A redis-server of this test's own, without persistence: a restart loses every message, as a
    production Redis without AOF does."""

    def __init__(self, directory: Path) -> None:
        assert REDIS_SERVER is not None
        self.port = free_port()
        self.directory = directory
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> PrivateRedis:
        self.directory.mkdir(parents=True, exist_ok=True)
        command = [
            REDIS_SERVER,
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
        ]
        log = (self.directory / "redis.log").open("ab")
        self.process = subprocess.Popen(command, cwd=self.directory, stdout=log, stderr=subprocess.STDOUT)
        _wait_port(self.port)
        return self

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=30)
        self.process = None

    def restart(self) -> None:
        self.stop()
        self.start()


class TcpProxy:
    """127.0.0.1:``port`` forwarded to ``target``. ``cut()`` drops every connection and refuses new ones
    (a database host gone from the network); ``restore()`` lets connections through again."""

    def __init__(self, target_host: str, target_port: int) -> None:
        self.target = (target_host, target_port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        self._down = threading.Event()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        threading.Thread(target=self._accept, name="proxy-accept", daemon=True).start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            if self._down.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._sockets |= {client, upstream}
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(source, sink), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (source, sink):
                self._drop(sock)

    def _drop(self, sock: socket.socket) -> None:
        with self._lock:
            self._sockets.discard(sock)
        with suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    def cut(self) -> None:
        self._down.set()
        with self._lock:
            sockets = list(self._sockets)
        for sock in sockets:
            self._drop(sock)

    def restore(self) -> None:
        self._down.clear()

    def close(self) -> None:
        self._closed.set()
        self.cut()
        self._listener.close()


@contextmanager
def private_redis(directory: Path) -> Iterator[PrivateRedis]:
    redis = PrivateRedis(directory).start()
    try:
        yield redis
    finally:
        redis.stop()


def referenced_blobs(settings: Settings, store: ArtifactStore) -> set[str]:
    """Every store key the registry names: bases, stages and their files, checkpoints, datasets."""
    keys: set[str] = set()
    with session_scope(settings.database_url) as session:
        manifests = list(session.scalars(select(Policy.base_artifact)))
        manifests += [k for k in session.scalars(select(Stage.artifact_key)) if k]
        keys |= {k for k in session.scalars(select(Stage.resume_artifact)) if k}
        keys |= set(session.scalars(select(Dataset.artifact_key)))
    for manifest in manifests:
        keys.add(manifest)
        keys |= set(read_manifest(store, manifest).values())
    return keys


def stored_blobs(settings: Settings) -> set[str]:
    """Every key of a local artifact store."""
    assert settings.artifact_root is not None
    root = Path(settings.artifact_root)
    return {p.name for p in root.rglob("*") if p.is_file() and ".tmp" not in p.relative_to(root).parts}


def orphaned_blobs(settings: Settings, store: ArtifactStore) -> set[str]:
    return stored_blobs(settings) - referenced_blobs(settings, store)
