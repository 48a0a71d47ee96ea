"""Pre-training jobs: a new base policy for a robot whose features match no base, trained by a worker
from uploaded datasets."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import UtcDatetime
from service.schemas.records import ProgressOut


class PretrainingDataset(BaseModel):
    filename: str
    num_episodes: int
    num_frames: int
    tasks: list[str]
    ignored_features: dict[str, str] = Field(default_factory=dict)


class PretrainingOut(BaseModel):
    """A pre-training job; once ``status`` is done, ``policy`` is a new policy at version 0."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "job_id": 9,
                    "policy": "arm-7",
                    "status": "running",
                    "progress": {
                        "phase": "pretrain",
                        "step": 1200,
                        "total": 3000,
                        "loss": 0.41,
                        "eta_s": 310.0,
                    },
                    "feature_schema": {"state_dim": 12, "action_dim": 7, "cameras": {}},
                    "settings": {"preset": "tiny", "steps": 3000, "batch_size": 64, "obs": "state"},
                    "datasets": [
                        {
                            "filename": "pick.tar.gz",
                            "num_episodes": 50,
                            "num_frames": 9000,
                            "tasks": ["pick up the cube"],
                            "ignored_features": {},
                        }
                    ],
                    "error": None,
                    "created_at": "2026-12-12T06:00:00Z",
                    "started_at": "2026-12-12T06:00:01Z",
                    "finished_at": None,
                }
            ]
        }
    )

    job_id: int
    policy: str = Field(description="The policy the job creates (it exists once the job is done).")
    status: str = Field(description="queued | running | done | failed")
    progress: ProgressOut
    feature_schema: dict[str, Any] = Field(description="What the datasets hold and the new policy will read.")
    settings: dict[str, Any] = Field(description="Preset, steps, batch size, observation mode, ...")
    datasets: list[PretrainingDataset]
    error: str | None
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
