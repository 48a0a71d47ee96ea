"""Shapes shared by every route: the error body, and the bounds of ids, versions and seeds."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

# The registry's integer columns are 32-bit on PostgreSQL: an id or version past this cannot exist, and
# asking the database about it is an error there (and on SQLite past 64 bits), so the edge refuses it.
DB_INT_MAX = 2**31 - 1
# torch's generators take seeds below 2**64; one bound for every seed keeps them all representable
# (the benchmark's noise seeds use all 63 bits). The OpenAPI document writes it as this integer.
SEED_MAX = 2**63 - 1
# Integer bounds past 2**53, which a double cannot hold: the document's generator writes every bound
# as a double, and service.api.openapi puts these back exactly.
EXACT_BOUNDS = (SEED_MAX,)

DbId = Annotated[int, Field(ge=0, le=DB_INT_MAX)]
Seed = Annotated[int, Field(ge=0, le=SEED_MAX)]


def _as_utc(value: datetime) -> datetime:
    """SQLite hands back naive datetimes; every registry time is UTC, so say so."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


UtcDatetime = Annotated[datetime, AfterValidator(_as_utc)]


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    """Every 4xx/5xx body; ``code`` is stable and machine-readable, ``message`` names the problem."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"error": {"code": "unknown_policy", "message": "no policy named 'arm-2'"}}]
        }
    )

    error: ErrorDetail


# The OpenAPI extension on a route's 422 response that names the codes it can answer with
# (service.api.openapi reads it); without it a route lists the validation of its parameters alone.
CODES_EXTENSION = "x-error-codes"


def error_responses(*statuses: int, invalid: tuple[str, ...] = ()) -> dict[int | str, dict[str, object]]:
    """OpenAPI ``responses`` entries for the error statuses a route can return; ``invalid`` names the
    codes of its 422 beside ``validation_error`` (its body's and parameters' own checks)."""
    entries: dict[int | str, dict[str, object]] = {status: {"model": ErrorResponse} for status in statuses}
    if 422 in statuses:
        entries[422] = {"model": ErrorResponse, CODES_EXTENSION: ["validation_error", *invalid]}
    return entries


# What a route that reads a policy's resource can answer besides its body.
READ_ERRORS = error_responses(401, 403, 404)
