"""Continual-learning stages: requests to learn a dataset, and their progress and records."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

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


def _as_dict(config: Any) -> Any:
    """A stage row's configuration (a ClareConfig) as its fields."""
    return config.to_dict() if hasattr(config, "to_dict") else config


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
                    "hyperparameters": {"adapter_steps": 2000},
                    "config": {"layer_kind": "projections_adaln", "gamma": 2.5, "adapter_steps": 2000},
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
    hyperparameters: dict[str, Any] = Field(description="The ClareConfig overrides asked for.")
    config: Annotated[dict[str, Any], BeforeValidator(_as_dict)] = Field(
        description="The ClareConfig the stage trains with: the policy's, updated by the hyperparameters."
    )
    dataset_id: int
    record: StageRecordOut | None = Field(description="clare's StageRecord once the stage is ready.")
    error: str | None
    timings: dict[str, Any]
    artifact_key: str | None
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
