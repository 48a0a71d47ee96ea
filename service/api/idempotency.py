"""``Idempotency-Key`` at the HTTP edge: the header, and the one wrapper every creating POST runs its
work in (``once``), which answers a retry with the first answer (``Idempotent-Replayed: true``), a
key sent with another request with 422 ``idempotency_key_reused`` and a key whose request is still
running with 409 ``idempotency_in_progress``. What is stored, and when, is
``service.registry.idempotency``."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Header
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.orm import Session

from clare_client.protocol import IDEMPOTENCY_HEADER
from service.core.errors import ApiError
from service.core.security import Principal
from service.registry.idempotency import KeyReused, StillRunning, idempotent

T = TypeVar("T")

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias=IDEMPOTENCY_HEADER,
        min_length=1,
        max_length=200,
        description="Any unique string (a UUID): a retry with the same key gets the first answer again "
        "and creates nothing.",
    ),
]


def fingerprint(*parts: Any) -> str:
    """What identifies the request a key was first used with (its body, fields, file hashes)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def once(
    session: Session,
    principal: Principal,
    key: str | None,
    scope: str,
    request: tuple[Any, ...],
    work: Callable[[], T],
    out: type[BaseModel],
    status: int | Callable[[], int],
) -> T | JSONResponse:
    """``work()``'s result, done at most once per caller, ``key`` and ``scope`` (the route) for one
    ``request`` (what identifies it: its body, fields, file hashes). A retry gets the result as the
    response model ``out`` and ``status`` (or what ``status()`` says once the work is done). Without a
    key the work simply runs."""
    owner = "dev" if principal.key_id is None else f"key:{principal.key_id}"
    try:
        with idempotent(session, owner, key, scope, fingerprint(*request)) as guard:
            if guard.replay is not None:
                replay = guard.replay
                return JSONResponse(replay.body, replay.status, headers={"Idempotent-Replayed": "true"})
            result = work()
            guard.complete(
                status if isinstance(status, int) else status(),
                out.model_validate(result).model_dump(mode="json"),
            )
            session.commit()
            return result
    except KeyReused as error:
        raise ApiError(
            422,
            "idempotency_key_reused",
            f"{IDEMPOTENCY_HEADER} {key!r} was first sent with a different request",
        ) from error
    except StillRunning as error:
        raise ApiError(
            409,
            "idempotency_in_progress",
            f"a request with {IDEMPOTENCY_HEADER} {key!r} is still running; retry",
        ) from error
