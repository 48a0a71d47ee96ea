"""Evaluation requests: simulated rollouts of a policy version on every task it has learned."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import DB_INT_MAX, SEED_MAX, UtcDatetime
from service.schemas.records import ProgressOut

MAX_ROLLOUTS = 100


class EvaluationCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"rollouts": 20, "max_steps": 300}]}
    )

    version: int | None = Field(
        None, ge=1, le=DB_INT_MAX, description="Version to evaluate; the current one by default."
    )
    rollouts: int = Field(10, ge=1, le=MAX_ROLLOUTS, description="Episodes per task, on fixed seeds.")
    max_steps: int = Field(300, ge=1, le=500, description="Simulator steps per episode.")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="Seed of the policy's sampling noise.")


class EvaluatedTask(BaseModel):
    task_index: int = Field(description="The stage n that learned the task: row n of r[n][m].")
    task: str = Field(description="Meta-World task name(s) of that stage's dataset.")


class EvaluationJobOut(BaseModel):
    """The queued evaluation; follow it at GET /v1/policies/{policy}/evaluations/jobs/{job_id}."""

    job_id: int = Field(description="Id of the evaluation job.")
    status: str = Field(description="queued | running | done | failed")
    policy: str
    version: int = Field(description="The stage m evaluated: column m of r[n][m].")
    rollouts: int
    max_steps: int
    tasks: list[EvaluatedTask]


class EvaluationJobStatus(BaseModel):
    """Where an evaluation job is; ``success_rates`` maps each learned stage n to r[n][version] once done."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "job_id": 4,
                    "policy": "arm-1",
                    "version": 2,
                    "status": "done",
                    "progress": {"phase": "done", "step": 0, "total": 0, "loss": None, "eta_s": None},
                    "error": None,
                    "success_rates": {"1": 0.9, "2": 0.75},
                    "created_at": "2026-12-12T06:00:00Z",
                    "started_at": "2026-12-12T06:00:01Z",
                    "finished_at": "2026-12-12T06:03:00Z",
                }
            ]
        }
    )

    job_id: int
    policy: str
    version: int
    status: str = Field(description="queued | running | done | failed")
    progress: ProgressOut
    error: str | None
    success_rates: dict[str, float] | None
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
