"""Policy versions: version n is the base checkpoint plus the artifacts of ready stages 1..n.

The one way to get a model out of the registry and the artifact store, shared by the API's serving
pool (the version robots act with), the worker's stage pipeline (version n-1, which stage n learns
on) and its evaluations. A version the registry does not have ready is a VersionNotFound carrying
the API's error code; ready stages without artifacts are a broken registry (IncompleteVersion).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy.orm import Session, sessionmaker

from service.registry import policies, stages
from service.registry.models import Policy
from service.store.base import ArtifactStore
from service.store.manifest import materialize

if TYPE_CHECKING:
    from clare.continual import ClarePolicy


class VersionNotFound(LookupError):
    """No such policy (``unknown_policy``) or no such ready version of it (``unknown_version``)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message

    @classmethod
    def not_ready(cls, name: str, version: int, newest: int) -> VersionNotFound:
        return cls("unknown_version", f"policy {name!r} has no ready version {version} (newest: {newest})")


class IncompleteVersion(RuntimeError):
    """The registry says a stage is ready, but it names no artifacts for it."""


@dataclass(frozen=True)
class VersionArtifacts:
    """Content addresses in the store: the base checkpoint's manifest and each stage's, in order."""

    base: str
    stages: tuple[str, ...]


def version_artifacts(session: Session, policy: Policy, version: int) -> VersionArtifacts:
    """The artifacts of ``version`` of ``policy``, which must be ready."""
    keys = stages.ready_artifacts(session, policy.id, version)
    if version > policy.current_version or len(keys) != version:
        raise VersionNotFound.not_ready(policy.name, version, policy.current_version)
    missing = [index for index, key in enumerate(keys, start=1) if not key]
    if missing:
        raise IncompleteVersion(f"policy {policy.name!r}: stages {missing} are ready but have no artifacts")
    return VersionArtifacts(policy.base_artifact, tuple(key for key in keys if key))


class VersionLoader:
    """Builds version n of a policy from the store, unpacking checkpoints under ``cache_dir``."""

    def __init__(self, sessions: sessionmaker[Session], store: ArtifactStore, cache_dir: Path) -> None:
        self.sessions = sessions
        self.store = store
        self.cache_dir = cache_dir

    def artifacts(self, policy_id: int, version: int) -> VersionArtifacts:
        with self.sessions() as session:
            policy = policies.get(session, policy_id)
            if policy is None:
                raise VersionNotFound("unknown_policy", f"policy {policy_id} no longer exists")
            return version_artifacts(session, policy, version)

    def load(self, policy_id: int, version: int) -> ClarePolicy:
        """The model of ``version``, loaded completely, in eval mode."""
        artifacts = self.artifacts(policy_id, version)
        base_dir = materialize(self.store, artifacts.base, self.cache_dir)
        stage_dirs = [materialize(self.store, key, self.cache_dir) for key in artifacts.stages]
        from clare.continual import load_version  # torch, imported once a model is loaded

        return load_version(base_dir, stage_dirs)
