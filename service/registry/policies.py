"""Policies in the registry: the one place a policy row is made (from the API, a pre-training job or
an export archive), looked up and moved to a new version."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqlalchemy import select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.registry.models import Policy
from service.registry.paging import EVERYTHING, Window

if TYPE_CHECKING:
    from clare.continual import ClarePolicy


class PolicyExists(Exception):
    """The name is taken; the caller's transaction failed and must be rolled back."""


def create(
    session: Session, name: str, description: str, model: ClarePolicy, base_artifact: str, version: int = 0
) -> Policy:
    """A new policy of ``model``'s schema and configuration whose base checkpoint is ``base_artifact``,
    at ``version`` (added and flushed, so it has its id; PolicyExists when the name is taken)."""
    policy = Policy(
        name=name,
        description=description,
        feature_schema=model.base.config.schema.to_dict(),
        policy_config={"policy": model.base.config.to_dict(), "clare": model.config.to_dict()},
        base_artifact=base_artifact,
        current_version=version,
    )
    session.add(policy)
    try:
        session.flush()
    except IntegrityError as error:
        raise PolicyExists(f"a policy named {name!r} already exists") from error
    return policy


def get(session: Session, policy_id: int) -> Policy | None:
    return session.get(Policy, policy_id)


def by_name(session: Session, name: str) -> Policy | None:
    return session.scalars(select(Policy).where(Policy.name == name)).first()


def listed(session: Session, window: Window = EVERYTHING) -> list[Policy]:
    """By id (the order they were created in)."""
    return list(session.scalars(window.apply(select(Policy).order_by(Policy.id))))


def current_versions(session: Session) -> list[tuple[int, str, int]]:
    """(id, name, current version) of every policy, by id: the one narrow query an API process's
    refresher makes every refresh interval."""
    query = select(Policy.id, Policy.name, Policy.current_version).order_by(Policy.id)
    return [(int(pid), str(name), int(version)) for pid, name, version in session.execute(query)]


def advance(session: Session, policy_id: int, version: int) -> bool:
    """version - 1 -> ``version`` (a stage was published); False when the policy is elsewhere."""
    moved = session.execute(
        update(Policy)
        .where(Policy.id == policy_id, Policy.current_version == version - 1)
        .values(current_version=version)
    )
    return bool(moved.rowcount)


def set_openpi_mapping(session: Session, policy_id: int, mapping: dict[str, Any] | None) -> None:
    """Store how openpi clients' keys map onto the policy's features (None: the default mapping)."""
    session.execute(update(Policy).where(Policy.id == policy_id).values(openpi_mapping=mapping))


def ping(session: Session) -> None:
    """Raises when the registry cannot be reached."""
    session.execute(text("SELECT 1"))
