"""Evaluation requests: simulated rollouts of a policy version on every task it has learned."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.evaluations import MAX_ROLLOUTS


class EvaluationCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"rollouts": 20, "max_steps": 300}]}
    )

    version: int | None = Field(None, ge=1, description="Version to evaluate; the current one by default.")
    rollouts: int = Field(10, ge=1, le=MAX_ROLLOUTS, description="Episodes per task, on fixed seeds.")
    max_steps: int = Field(300, ge=1, le=500, description="Simulator steps per episode.")
    seed: int = Field(0, ge=0, description="Seed of the policy's sampling noise.")


class EvaluatedTask(BaseModel):
    task_index: int = Field(description="The stage n that learned the task: row n of r[n][m].")
    task: str = Field(description="Meta-World task name(s) of that stage's dataset.")


class EvaluationJobOut(BaseModel):
    policy: str
    version: int = Field(description="The stage m evaluated: column m of r[n][m].")
    rollouts: int
    max_steps: int
    tasks: list[EvaluatedTask]
