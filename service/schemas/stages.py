"""Continual-learning stages: requests to learn a dataset, and their progress and records."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from clare_client.protocol import StageStatus
from service.schemas.common import DB_INT_MAX, UtcDatetime
from service.schemas.records import ProgressOut, StageRecordOut


class StageCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"dataset_id": 3, "hyperparameters": {"adapter_steps": 2000}}]},
    )

    dataset_id: int = Field(ge=0, le=DB_INT_MAX, description="A dataset of this policy.")
    hyperparameters: dict[str, Any] = Field(default_factory=dict, description="ClareConfig overrides.")


class StageOut(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": 7,
                    "index": 2,
                    "status": "running",
                    "progress": {"phase": "adapters", "step": 400, "total": 2000, "loss": 0.31, "eta_s": 95},
                    "hyperparameters": {},
                    "dataset_id": 3,
                    "record": None,
                    "error": None,
                    "timings": {},
                    "artifact_key": None,
                    "created_at": "2026-12-12T06:00:00Z",
                    "started_at": "2026-12-12T06:00:02Z",
                    "finished_at": None,
                }
            ]
        },
    )

    id: int
    index: int = Field(description="Stage number n; version n = base + stages 1..n.")
    status: str = Field(description=" | ".join(StageStatus))
    progress: ProgressOut
    hyperparameters: dict[str, Any]
    dataset_id: int
    record: StageRecordOut | None = Field(description="clare's StageRecord once the stage is ready.")
    error: str | None
    timings: dict[str, Any]
    artifact_key: str | None
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
