"""Continual-learning stages: requests to learn a dataset, and their progress and records."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from clare_client.protocol import StageStatus
from service.schemas.common import DB_INT_MAX, UtcDatetime
from service.schemas.records import ProgressOut, RecordSummaryOut, StageRecordOut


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


_EXAMPLE: dict[str, Any] = {
    "id": 7,
    "index": 2,
    "status": "running",
    "progress": {"phase": "adapters", "step": 400, "total": 2000, "loss": 0.31, "eta_s": 95},
    "hyperparameters": {"adapter_steps": 2000},
    "config": {"layer_kind": "instructed_adaln", "gamma": 2.5, "adapter_steps": 2000},
    "dataset_id": 3,
    "error": None,
    "timings": {},
    "artifact_key": None,
    "created_at": "2026-12-12T06:00:00Z",
    "started_at": "2026-12-12T06:00:02Z",
    "finished_at": None,
}


class StageFields(BaseModel):
    """What a stage answers with in every form: all of it but its record and summary."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    index: int = Field(description="Stage number n; version n = base + stages 1..n.")
    status: str = Field(description=" | ".join(StageStatus))
    progress: ProgressOut
    hyperparameters: dict[str, Any] = Field(description="The ClareConfig overrides asked for.")
    config: Annotated[dict[str, Any], BeforeValidator(_as_dict)] = Field(
        description="The ClareConfig the stage trains with: the policy's, updated by the hyperparameters."
    )
    dataset_id: int
    error: str | None
    timings: dict[str, Any]
    artifact_key: str | None
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None


class StageOut(StageFields):
    """One stage with its full record (GET .../stages/{n}, and what creating or cancelling one answers)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{**_EXAMPLE, "record": None}]})

    record: StageRecordOut | None = Field(description="clare's StageRecord once the stage is ready.")


class StageListed(StageFields):
    """A stage of a list page as the registry reads it without its record: what StageSummaryOut
    answers unless the record is asked for. Validating this, not StageSummaryOut, is what keeps the
    deferred record column unread."""

    summary: RecordSummaryOut | None = Field(
        description="What the record says in brief, warnings included, once the stage is ready; its size "
        "does not grow with the stage count."
    )


class StageSummaryOut(StageListed):
    """A stage as GET .../stages lists it: everything but the record, which grows with the stage count
    (hundreds of kilobytes for a late stage), and the record's summary instead."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    **_EXAMPLE,
                    "status": "ready",
                    "progress": {"phase": "ready", "step": 1, "total": 1, "loss": 0.12, "eta_s": 0.0},
                    "artifact_key": "3f9a0c2e51d84b7a",
                    "finished_at": "2026-12-12T06:20:41Z",
                    "summary": {
                        "tasks": ["push the block"],
                        "adapters_added": 1,
                        "warnings": [],
                        "adapter_parameters": 16384,
                        "discriminator_parameters": 8320,
                        "layers": [
                            {
                                "name": "proj_cond",
                                "expanded": True,
                                "adapter": 1,
                                "reason": "all z-scores > gamma=2.5",
                                "earlier": 1,
                                "lowest": [[1, 4.1]],
                            }
                        ],
                    },
                }
            ]
        }
    )

    record: StageRecordOut | None = Field(
        default=None,
        description="Only with ?include=record (and then null until the stage is ready): clare's "
        "StageRecord, as GET .../stages/{n} answers it. Absent otherwise.",
    )
