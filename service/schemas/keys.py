"""API keys as the admin sees them; the secret itself is returned once, at creation."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from clare_client.protocol import Role
from service.schemas.common import UtcDatetime


class KeyCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"role": "robot", "name": "arm-1"}]}
    )

    role: Role
    name: str = Field(default="", max_length=128)


class KeyOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    prefix: str
    role: str
    name: str
    created_at: UtcDatetime
    revoked_at: UtcDatetime | None


class KeyCreated(KeyOut):
    key: str = Field(description="The bearer secret; shown only in this response.")
