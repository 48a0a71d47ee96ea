"""What routes depend on, each as an ``Annotated`` type a route's parameter names: the app's
services (``ServicesDep``), a database session (``SessionDep``), the caller admitted by role
(``Robot``, ``Viewer``, ``Operator``, ``Admin``; ``MayRead`` where a key is optional), a page
(``PageDep``), the path's policy (``PolicyDep``) and ids (``PathId``)."""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from clare_client.protocol import Role
from service.api.pagination import Page, page
from service.core.config import Settings
from service.core.errors import ApiError
from service.core.metrics import Metrics
from service.core.security import DEV_PRINCIPAL, Principal, allows
from service.jobs.queue import JobQueue
from service.registry import audit as audit_log
from service.registry import policies
from service.registry.keys import KeyCache
from service.registry.models import Policy
from service.schemas.common import DB_INT_MAX
from service.serving.pool import ServingPool
from service.serving.traffic import ActTraffic
from service.store.base import ArtifactStore

# A path's id or number: anything the column could hold (a negative one is simply not found), nothing
# beyond (a 422 validation_error, never a database error).
PathId = Annotated[int, Path(ge=-DB_INT_MAX - 1, le=DB_INT_MAX)]


@dataclass
class Services:
    """Everything one app instance holds; stored on ``app.state.services``."""

    settings: Settings
    session_factory: sessionmaker[Session]
    store: ArtifactStore
    queue: JobQueue
    pool: ServingPool
    metrics: Metrics
    traffic: ActTraffic
    keys: KeyCache
    auth_enabled: bool


def services(request: Request) -> Services:
    return request.app.state.services


def get_session(svc: Services = Depends(services)) -> Iterator[Session]:
    with svc.session_factory() as session:
        yield session


_bearer = HTTPBearer(auto_error=False, description="An API key from `clare keys create --role R`.")


def require(role: Role) -> Callable[..., Coroutine[Any, Any, Principal]]:
    """A dependency that admits callers whose key's role grants ``role`` (admin grants everything)."""

    async def check(
        request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)
    ) -> Principal:
        key = credentials.credentials if credentials and credentials.scheme.lower() == "bearer" else None
        return await authenticate(request.app.state.services, key, role)

    check.__name__ = f"require_{role.value}"
    return check


async def may_read(
    request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)
) -> bool:
    """Whether the caller's key may read (viewer, operator, admin), for a route open to anyone that
    tells readers more; a missing, unknown or unverifiable key (the registry down) is False, never a 401."""
    key = credentials.credentials if credentials and credentials.scheme.lower() == "bearer" else None
    svc: Services = request.app.state.services
    if svc.auth_enabled and not key:
        return False
    try:
        await authenticate(svc, key, Role.viewer)
    except Exception:  # noqa: BLE001 - any refusal or failure means "no"
        return False
    return True


def bearer_key(authorization: str | None, schemes: tuple[str, ...] = ("bearer",)) -> str | None:
    """The key of an ``Authorization: Bearer <key>`` header (a websocket's, where no dependency runs);
    ``schemes`` may admit others, such as openpi's ``Api-Key``."""
    scheme, _, key = (authorization or "").partition(" ")
    return (key.strip() or None) if scheme.lower() in schemes else None


async def authenticate(svc: Services, key: str | None, role: Role) -> Principal:
    """The principal of ``key`` if its role grants ``role``; the 401 or 403 otherwise. Lookups are
    cached (``KeyCache``), so a long-lived connection may re-check its key on every message."""
    if not svc.auth_enabled:
        return DEV_PRINCIPAL
    if not key:
        raise ApiError(401, "missing_key", "send the API key as 'Authorization: Bearer <key>'")
    principal = svc.keys.cached(key)
    if principal is KeyCache.MISS:
        principal = await run_in_threadpool(svc.keys.lookup, svc.session_factory, key)
    if principal is None:
        raise ApiError(401, "invalid_key", "the API key is unknown or revoked")
    if not allows(principal.role, role):
        raise ApiError(
            403,
            "forbidden",
            f"a {principal.role.value} key may not do this; it needs the {role.value} role",
        )
    return principal


def audit(session: Session, principal: Principal, action: str, target: str, **details: Any) -> None:
    """Record who changed what, in the same transaction as the change."""
    audit_log.record(session, principal.name, action, target, principal.key_id, **details)


SessionDep = Annotated[Session, Depends(get_session)]


def policy_row(policy: str, session: SessionDep) -> Policy:
    """The policy the path's ``{policy}`` names; 404 ``unknown_policy`` when there is none."""
    row = policies.by_name(session, policy)
    if row is None:
        raise ApiError(404, "unknown_policy", f"no policy named {policy!r}")
    return row


# A route's policy, read once the caller is admitted (name the role's dependency first).
PolicyDep = Annotated[Policy, Depends(policy_row)]
ServicesDep = Annotated[Services, Depends(services)]
PageDep = Annotated[Page, Depends(page)]
Robot = Annotated[Principal, Depends(require(Role.robot))]
Viewer = Annotated[Principal, Depends(require(Role.viewer))]
Operator = Annotated[Principal, Depends(require(Role.operator))]
Admin = Annotated[Principal, Depends(require(Role.admin))]
MayRead = Annotated[bool, Depends(may_read)]
