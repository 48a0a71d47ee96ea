"""Who may do what: the grants of each role, the caller as a Principal, and the hash a bearer key is
stored and looked up by (its keys are the registry's: service.registry.keys)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from clare_client.protocol import Role

# What each role may do; admin implies everything, operators may also read.
GRANTS: dict[Role, frozenset[Role]] = {
    Role.admin: frozenset(Role),
    Role.operator: frozenset({Role.operator, Role.viewer}),
    Role.viewer: frozenset({Role.viewer}),
    Role.robot: frozenset({Role.robot}),
}


def allows(role: Role, needed: Role) -> bool:
    return needed in GRANTS[role]


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's id (None in development mode), its role and a printable name."""

    key_id: int | None
    role: Role
    name: str


DEV_PRINCIPAL = Principal(key_id=None, role=Role.admin, name="dev-no-auth")


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()
