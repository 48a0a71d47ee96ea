"""The act endpoint: one observation in, one action chunk out."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import DB_INT_MAX, SEED_MAX
from service.schemas.records import LayerRouting

NOVELTY_DESCRIPTION = (
    "How unfamiliar the observation looked to every learned stage, in [0, 1] (monotone in the combined "
    "z-score of the frames and the instruction); novel is true from the threshold on, 0.5, where the "
    "observation lies the configuration's novelty_z spreads above the best stage's typical error. "
    "null for a base model."
)


class ActRequest(BaseModel):
    """The JSON form. ``observation`` uses the policy batch names: each of the policy's state keys
    (``observation.state``, and others such as ``observation.environment_state`` where its schema splits
    the state; each a list of floats) and ``observation.images.<cam>`` (base64 PNG/JPEG, or H x W x 3
    nested lists of 0..255). Features the policy does not use are ignored and listed in the answer's
    ``ignored_features`` (``strict``: refused instead). The same keys in a msgpack-numpy body
    (Content-Type application/msgpack) carry numpy arrays."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "observation": {"observation.state": [0.1, -0.2, 0.05, 0.0]},
                    "task": "push the puck to the goal",
                    "version": None,
                    "seed": 0,
                }
            ]
        },
    )

    observation: dict[str, Any]
    task: str = Field(min_length=1, max_length=1000)
    version: int | None = Field(
        default=None, ge=0, le=DB_INT_MAX, description="Pin a model version; default: newest."
    )
    seed: int | None = Field(
        default=None, ge=0, le=SEED_MAX, description="Seeds the noise: same seed, same chunk."
    )
    strict: bool = Field(
        default=False,
        description="Refuse features the policy does not use (422 unknown_feature) instead of ignoring them.",
    )


class Timing(BaseModel):
    """Server-side milliseconds of one act call; requests arriving together share one batched call."""

    decode_ms: float
    inference_ms: float = Field(description="The batched model call that answered this request.")
    total_ms: float
    queue_ms: float = Field(default=0.0, description="Waiting for the batch: other requests, the window.")
    batch_size: int = Field(default=1, description="Requests the batched call answered, this one included.")


class ActResponse(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "policy": "arm-1",
                    "model_version": 2,
                    "actions": [[0.1, 0.0, -0.3, 1.0]],
                    "routing": {"proj_state": {"discriminator": 1, "adapter": 1, "errors": [0.4, 0.1]}},
                    "novelty": 0.4,
                    "novel": False,
                    "novelty_threshold": 0.5,
                    "ignored_features": [],
                    "timing": {
                        "decode_ms": 0.1,
                        "inference_ms": 4.2,
                        "total_ms": 4.6,
                        "queue_ms": 0.0,
                        "batch_size": 1,
                    },
                }
            ]
        }
    )

    policy: str
    model_version: int
    actions: list[list[float]] = Field(description="The chunk, H x action_dim, in dataset units.")
    routing: dict[str, LayerRouting] = Field(
        description="Per expandable layer: the chosen discriminator and adapter, and each discriminator's "
        "error."
    )
    novelty: float | None = Field(ge=0.0, le=1.0, description=NOVELTY_DESCRIPTION)
    novel: bool | None = Field(description="novelty >= novelty_threshold; null for a base model.")
    novelty_threshold: float = Field(description="The score at which an observation counts as novel: 0.5.")
    ignored_features: list[str] = Field(
        description="Features of the observation the policy does not use, left out (not an error)."
    )
    timing: Timing


class MsgpackArray(BaseModel):
    """A numpy array in a msgpack body (msgpack-numpy, the openpi wire format)."""

    model_config = ConfigDict(populate_by_name=True)

    ndarray: bool = Field(alias="__ndarray__", description="Always true: marks the map as an array.")
    data: bytes = Field(description="The array's raw bytes, C order (msgpack bin).")
    dtype: str = Field(description="numpy dtype string, e.g. '<f4' for the state, '|u1' for images.")
    shape: list[int]


class ActRequestMsgpack(BaseModel):
    """The msgpack form (Content-Type application/msgpack): the JSON form's keys, with each feature a
    msgpack-numpy array (float state, uint8 H x W x 3 images), image bytes (PNG/JPEG) or a list."""

    observation: dict[str, MsgpackArray | bytes | list[Any]]
    task: str
    version: int | None = None
    seed: int | None = None
    strict: bool = False


class ActResponseMsgpack(BaseModel):
    """The msgpack answer to a msgpack request: ActResponse's keys, ``actions`` as a float32 array."""

    policy: str
    model_version: int
    actions: MsgpackArray = Field(description="float32 (H, action_dim).")
    routing: dict[str, LayerRouting]
    novelty: float | None = Field(ge=0.0, le=1.0, description=NOVELTY_DESCRIPTION)
    novel: bool | None
    novelty_threshold: float
    ignored_features: list[str]
    timing: Timing


class ActSocketMetadata(BaseModel):
    """The first frame of ``/v1/policies/{policy}/act/ws`` (msgpack): what the policy takes and answers
    with. Every later frame from the client is an ActRequestMsgpack (binary) or ActRequest (text, JSON)
    and is answered by an ActResponseMsgpack or ActResponse, or by an ErrorResponse frame."""

    policy: str
    model_version: int = Field(description="The version serving when the connection opened.")
    feature_schema: dict[str, Any]
    chunk_size: int = Field(description="Actions per chunk (H).")
    n_action_steps: int = Field(description="Actions of a chunk the policy was trained to execute.")
