"""What stages added: adapters, discriminators with their statistics and links, and evaluations."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import UtcDatetime


class AdapterOut(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"id": 1, "layer": "proj_state", "index": 0, "stage": 1, "num_params": 264196}]
        }
    )

    id: int
    layer: str
    index: int = Field(description="Position of the adapter among this layer's adapters.")
    stage: int = Field(description="Index of the stage that added it.")
    num_params: int


class DiscriminatorOut(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": 4,
                    "layer": "proj_state",
                    "stage": 2,
                    "running_mean": 0.12,
                    "running_std": 0.03,
                    "effective_std": 0.03,
                    "adapter_id": 1,
                    "adapter_index": 0,
                    "auxiliary": True,
                }
            ]
        }
    )

    id: int
    layer: str
    stage: int
    running_mean: float
    running_std: float
    effective_std: float | None = Field(
        description="The standard deviation z-scores divide by: running_std, but at least "
        "std_floor_ratio x running_mean; null for discriminators recorded before it was stored."
    )
    adapter_id: int
    adapter_index: int = Field(description="Index (within the layer) of the adapter it routes to.")
    auxiliary: bool = Field(description="True when the stage added no adapter here and linked an old one.")


class EvaluationOut(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "task": "hammer",
                    "task_index": 1,
                    "stage_index": 3,
                    "success_rate": 0.9,
                    "rollouts": 20,
                    "created_at": "2026-12-12T06:00:00Z",
                }
            ]
        },
    )

    task: str
    task_index: int = Field(description="n: the stage that learned the task.")
    stage_index: int = Field(description="m: the stage after which it was evaluated.")
    success_rate: float
    rollouts: int
    created_at: UtcDatetime
