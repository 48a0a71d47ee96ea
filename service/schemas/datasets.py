"""Uploaded demonstration datasets."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import UtcDatetime


class DatasetOut(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": 3,
                    "sha256": "2c26b46b68ffc68ff99b453c1d30413413422d706483bfa0f98a5e886266e7ae",
                    "format": "lerobot",
                    "filename": "hammer.tar.gz",
                    "tasks": ["hammer a nail"],
                    "num_episodes": 50,
                    "num_frames": 7500,
                    "fps": 20,
                    "size_bytes": 1048576,
                    "artifact_key": "2c26b46b68ffc68ff99b453c1d30413413422d706483bfa0f98a5e886266e7ae",
                    "ignored_features": {
                        "observation.environment_state": "not one of the state keys ['observation.state']",
                        "observation.images.top": "a camera the policy does not use",
                    },
                    "created_at": "2026-12-12T06:00:00Z",
                    "duplicate": False,
                }
            ]
        },
    )

    id: int
    sha256: str
    format: str
    filename: str
    tasks: list[str]
    num_episodes: int
    num_frames: int
    fps: int
    size_bytes: int
    artifact_key: str
    ignored_features: dict[str, str] = Field(
        default_factory=dict,
        description="Every feature of the file the policy does not use (not read, not stored for training), "
        "with the reason; to use one, create a policy whose feature_schema names it.",
    )
    created_at: UtcDatetime
    duplicate: bool = Field(default=False, description="True when this exact file was uploaded before.")
