"""Models in memory, one holder per policy. A new version is loaded completely before a pointer swap
makes it current; a failed load is logged and the old version keeps serving. The current version only
moves forward: a request that read an older version number than the one swapped in meanwhile is
answered by the newer one (versions are only ever added), so once a process serves version n no
unpinned act gets an older one."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from clare.data.schema import FeatureSchema
from service.core.errors import ApiError, registry_unreachable
from service.core.outage import registry_outage
from service.registry import policies
from service.registry.versions import VersionLoader, VersionNotFound
from service.serving.batching import Batcher, BatchSettings, ServingObserver
from service.store.base import ArtifactStore

if TYPE_CHECKING:
    from clare.continual import ClarePolicy

log = logging.getLogger("clare.service.serving")


@dataclass(frozen=True)
class PolicyInfo:
    """What act needs to know about a policy, cached for ``refresh_s`` between registry reads."""

    id: int
    name: str
    schema: FeatureSchema
    current_version: int
    read_at: float
    openpi_mapping: dict[str, Any] | None = None  # the stored mapping of openpi clients' keys, if any


@dataclass
class LoadedModel:
    """One version in memory and the batcher that serves it (versions never share a batch)."""

    version: int
    model: Any  # FlowMatchingPolicy or clare.continual.ClarePolicy
    loaded_at: float = field(default_factory=time.time)
    lock: threading.Lock = field(default_factory=threading.Lock)
    batching: BatchSettings = field(default_factory=BatchSettings)
    policy: str = ""
    observer: ServingObserver | None = None
    _batcher: Batcher | None = field(default=None, repr=False)

    @property
    def batcher(self) -> Batcher:
        """Made on the first request, so a model that is loaded but never asked starts no thread."""
        if self._batcher is None:
            with self.lock:
                if self._batcher is None:
                    self._batcher = Batcher(
                        self.model, self.version, self.batching, self.policy, self.observer, self.lock
                    )
        return self._batcher


class ModelHolder:
    """The current version of one policy plus a few pinned older ones.

    A new version loads in a background thread while the old one keeps answering, so a robot's control
    loop never stalls on a model load; it is swapped in (one pointer assignment) only once it loaded
    completely. Only when nothing is loaded yet does a request wait for the load.
    """

    def __init__(
        self,
        policy_id: int,
        loader: Callable[[int, int], Any],
        pinned_capacity: int = 2,
        retry_s: float = 30.0,
        batching: BatchSettings | None = None,
        observer: ServingObserver | None = None,
        name: str = "",
    ) -> None:
        self.policy_id = policy_id
        self.name = name or str(policy_id)
        self.batching = batching or BatchSettings()
        self.observer = observer
        self.retry_s = retry_s
        self._failed_at: dict[int, float] = {}
        self._loader = loader
        self._lock = threading.Lock()  # one load at a time
        self._state = threading.Lock()  # guards _loading and _thread
        self._loading: int | None = None
        self._thread: threading.Thread | None = None
        self.current: LoadedModel | None = None
        self.last_error: str | None = None
        self._pinned: OrderedDict[int, LoadedModel] = OrderedDict()
        self._pinned_capacity = pinned_capacity

    def ensure_current(self, version: int) -> LoadedModel:
        """The model to answer with while ``version`` is the newest ready one."""
        current = self.current
        if current is not None and current.version >= version:
            return current  # newer than the caller's read of the registry: swapped in since
        if current is None:
            failed_at = self._failed_at.get(version)
            if failed_at is not None and time.monotonic() - failed_at < self.retry_s:
                raise ApiError(
                    503, "model_unavailable", self.last_error or f"version {version} failed to load"
                )
            with self._lock:
                if self.current is None:
                    self._load(version, background=False)
                assert self.current is not None
                return self.current
        self._load_in_background(version)
        return current

    def require(self, version: int) -> LoadedModel:
        """Exactly ``version`` as the current model: a robot that pins the newest version is never
        answered by the previous one, so it waits for the load instead (and gets a 503 if it fails)."""
        current = self.current
        if current is not None and current.version > version:
            return self.pinned(version)  # a newer version was swapped in since the caller's read
        with self._lock:
            current = self.current
            if current is None or current.version < version:
                self._load(version, background=False)
            current = self.current
            if current is None or current.version != version:
                raise ApiError(
                    503, "model_unavailable", self.last_error or f"version {version} is not loaded"
                )
            return current

    def advance(self, version: int) -> bool:
        """Load ``version`` in the calling thread and swap it in, unless this version or a newer one
        serves already or it failed to load less than ``retry_s`` ago; True when it serves now (the
        background refresher's call, so the act that follows a publication finds it loaded)."""
        if self._serves(version):
            return True
        failed_at = self._failed_at.get(version)
        if failed_at is not None and time.monotonic() - failed_at < self.retry_s:
            return False
        with self._lock:
            if not self._serves(version):
                self._load(version, background=True)
        return self._serves(version)

    def _serves(self, version: int) -> bool:
        current = self.current
        return current is not None and current.version >= version

    def wait(self, timeout: float | None = None) -> None:
        """Block until a background load under way has finished (tests, orderly shutdown)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def _load_in_background(self, version: int) -> None:
        failed_at = self._failed_at.get(version)
        if failed_at is not None and time.monotonic() - failed_at < self.retry_s:
            return  # do not retry a broken version on every request
        with self._state:
            if self._loading is not None:
                return
            self._loading = version
            self._thread = threading.Thread(
                target=self._background,
                args=(version,),
                name=f"load-policy-{self.policy_id}-v{version}",
                daemon=True,
            )
            self._thread.start()

    def _background(self, version: int) -> None:
        try:
            with self._lock:
                if not self._serves(version):  # the refresher may have loaded it meanwhile
                    self._load(version, background=True)
        finally:
            with self._state:
                self._loading = None

    def _load(self, version: int, background: bool) -> None:
        try:
            model = self._loader(self.policy_id, version)
        except Exception as error:
            self._failed_at[version] = time.monotonic()
            self.last_error = f"loading version {version} failed: {error}"
            current = self.current
            if current is not None:
                log.error(
                    "policy %s: %s; still serving version %s",
                    self.policy_id,
                    self.last_error,
                    current.version,
                )
                return
            log.error("policy %s: %s; nothing to serve", self.policy_id, self.last_error)
            if background:
                return
            if isinstance(error, ApiError):
                raise
            raise ApiError(503, "model_unavailable", self.last_error) from error
        self.current = self._loaded(version, model)
        if self.observer is not None:
            self.observer.served(self.name, version)
        self.last_error = None
        self._failed_at.pop(version, None)
        log.info("policy %s: now serving version %s", self.policy_id, version)

    def _loaded(self, version: int, model: Any) -> LoadedModel:
        return LoadedModel(version, model, batching=self.batching, policy=self.name, observer=self.observer)

    def pinned(self, version: int) -> LoadedModel:
        """An explicitly requested version, loaded beside the current one without replacing it."""
        current = self.current
        if current is not None and current.version == version:
            return current
        with self._lock:
            if version in self._pinned:
                self._pinned.move_to_end(version)
                return self._pinned[version]
            try:
                loaded = self._loaded(version, self._loader(self.policy_id, version))
            except ApiError:
                raise
            except Exception as error:
                log.error("policy %s: loading pinned version %s failed: %s", self.policy_id, version, error)
                raise ApiError(
                    503, "model_unavailable", f"version {version} could not be loaded: {error}"
                ) from error
            self._pinned[version] = loaded
            while len(self._pinned) > self._pinned_capacity:
                self._pinned.popitem(last=False)
            return loaded


class ServingPool:
    """Every policy this process serves, by name."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        store: ArtifactStore,
        cache_dir: Path,
        refresh_s: float = 1.0,
        batching: BatchSettings | None = None,
        observer: ServingObserver | None = None,
        preload: int = 16,
    ) -> None:
        self.session_factory = session_factory
        self.versions = VersionLoader(session_factory, store, cache_dir)
        self.refresh_s = refresh_s
        self.preload = preload
        self.batching = batching or BatchSettings()
        self.observer = observer
        self._lock = threading.Lock()
        self._info: dict[str, PolicyInfo] = {}
        self._holders: dict[int, ModelHolder] = {}

    def info(self, name: str, *, fresh: bool = False) -> PolicyInfo:
        cached = self._info.get(name)
        now = time.monotonic()
        if cached is not None and not fresh and now - cached.read_at < self.refresh_s:
            return cached
        try:
            info = self._read_info(name, now)
        except SQLAlchemyError as error:
            if cached is None or not registry_unreachable(error):
                raise
            # The registry is down: the versions this process has loaded keep serving, as last read.
            registry_outage.failed(
                f"act of {name} (served as last read, version {cached.current_version})", error
            )
            return cached
        registry_outage.ok()
        return info

    def _read_info(self, name: str, now: float) -> PolicyInfo:
        with self.session_factory() as session:
            policy = policies.by_name(session, name)
            if policy is None:
                self._info.pop(name, None)
                raise ApiError(404, "unknown_policy", f"no policy named {name!r}")
            info = PolicyInfo(
                policy.id,
                policy.name,
                FeatureSchema.from_dict(policy.feature_schema),
                policy.current_version,
                now,
                policy.openpi_mapping,
            )
        self._info[name] = info
        return info

    def holder(self, policy_id: int, name: str = "") -> ModelHolder:
        """The holder of one policy's models; ``name`` labels its batchers' metrics."""
        with self._lock:
            if policy_id not in self._holders:
                self._holders[policy_id] = ModelHolder(
                    policy_id, self._load, batching=self.batching, observer=self.observer, name=name
                )
            return self._holders[policy_id]

    def _load(self, policy_id: int, version: int) -> ClarePolicy:
        try:
            return self.versions.load(policy_id, version)
        except VersionNotFound as error:
            raise _not_found(error) from error

    def model_for(self, info: PolicyInfo, version: int | None) -> LoadedModel:
        holder = self.holder(info.id, info.name)
        if version is not None and version > info.current_version:
            info = self.info(info.name, fresh=True)  # published since the cached read?
        if version is None:
            return holder.ensure_current(info.current_version)
        if version == info.current_version:
            return holder.require(version)
        if version > info.current_version:
            raise _not_found(VersionNotFound.not_ready(info.name, version, info.current_version))
        return holder.pinned(version)

    def published(self) -> list[tuple[int, str, int]]:
        """(id, name, current version) of the policies to keep loaded: every one this process holds
        models of, and further ones by id while fewer than ``preload`` are held (one registry read)."""
        with self.session_factory() as session:
            rows = policies.current_versions(session)
        with self._lock:
            held = set(self._holders)
            for gone in held - {pid for pid, _, _ in rows}:
                del self._holders[gone]  # deleted: its models go, and so does its error
        room = self.preload - len(held)
        chosen = []
        for row in rows:
            if row[0] in held:
                chosen.append(row)
            elif room > 0:
                chosen.append(row)
                room -= 1
        return chosen

    def refresh(self, rows: list[tuple[int, str, int]] | None = None) -> list[str]:
        """One pass of the background refresher: load each published version this process does not
        serve yet, in this thread, and swap it in; returns the names of those that still do not serve
        (their load failed and is retried after the holder's ``retry_s``)."""
        behind = []
        for policy_id, name, version in self.published() if rows is None else rows:
            if not self.holder(policy_id, name).advance(version):
                behind.append(name)
        return behind

    def errors(self) -> dict[int, str]:
        return {pid: holder.last_error for pid, holder in self._holders.items() if holder.last_error}


def _not_found(error: VersionNotFound) -> ApiError:
    return ApiError(404, error.code, error.message)
