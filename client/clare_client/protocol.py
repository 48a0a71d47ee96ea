"""The words the CLARE service and its clients share, with no dependencies: the statuses of stages and
jobs, the roles of API keys, the error codes of every ``{"error": {"code", "message"}}`` answer, and
the names of the act body's features and of the headers.

The server's registry stores these statuses (its check constraints admit exactly them), its routes
answer with these codes, and a robot's client reads both, so one module says what each value means.

The catalogue lists every error code the service answers with, its HTTP status and what it means.
OpenAPI lists them per status on every route (service.api.openapi), and tests/test_openapi.py checks
that each code raised anywhere in service/ and clare.data is listed here: a new error code is added to
this table, and it is documented everywhere at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class StageStatus(StrEnum):
    """Where a stage is (the ``stages.status`` column): queued -> running -> ready, or failed or
    cancelled."""

    QUEUED = "queued"
    RUNNING = "running"
    READY = "ready"
    FAILED = "failed"
    CANCELLED = "cancelled"


# A worker still has to act on these.
PENDING = (StageStatus.QUEUED, StageStatus.RUNNING)
# These keep their stage number; failed or cancelled stages after the last of them give theirs back.
LIVE = (*PENDING, StageStatus.READY)
# Nothing changes a stage in these any more (but superseding a failed or cancelled one).
FINAL = (StageStatus.READY, StageStatus.FAILED, StageStatus.CANCELLED)


class JobStatus(StrEnum):
    """Where a job that is not a stage is (an evaluation, a pre-training run): the ``jobs.status``
    column."""

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class Role(StrEnum):
    """What an API key may do: robot (act), operator (datasets, stages, evaluations), admin
    (everything), viewer (read)."""

    robot = "robot"
    operator = "operator"
    admin = "admin"
    viewer = "viewer"


# The act body: the policy batch's feature names.
STATE_KEY = "observation.state"
IMAGE_PREFIX = "observation.images."
TASK_KEY = "task"
# The act body's encodings.
JSON = "application/json"
MSGPACK = "application/msgpack"
# A retry of a creating POST with the same key gets the first answer again.
IDEMPOTENCY_HEADER = "Idempotency-Key"
# A list route's next page.
NEXT_CURSOR = "X-Next-Cursor"


@dataclass(frozen=True)
class ErrorCode:
    code: str
    status: int
    meaning: str


CATALOGUE: tuple[ErrorCode, ...] = (
    ErrorCode("bad_request", 400, "the request could not be parsed (e.g. a malformed multipart body)"),
    ErrorCode("untrusted_host", 400, "the Host header is not one of CLARE_TRUSTED_HOSTS"),
    ErrorCode("missing_key", 401, "no `Authorization: Bearer <key>` header"),
    ErrorCode("invalid_key", 401, "the API key is unknown or revoked"),
    ErrorCode("unauthorized", 401, "not authenticated"),
    ErrorCode("forbidden", 403, "the key's role may not do this"),
    ErrorCode("not_found", 404, "no such route"),
    ErrorCode("unknown_policy", 404, "no policy of that name"),
    ErrorCode("unknown_version", 404, "the policy has no such version (yet)"),
    ErrorCode("unknown_dataset", 404, "the policy has no such dataset"),
    ErrorCode("unknown_stage", 404, "the policy has no such stage"),
    ErrorCode("unknown_evaluation", 404, "the policy has no such evaluation job"),
    ErrorCode("unknown_pretraining", 404, "no such pre-training job"),
    ErrorCode("unknown_key", 404, "no API key with that id"),
    ErrorCode("method_not_allowed", 405, "the route does not take this method"),
    ErrorCode("conflict", 409, "the request conflicts with the current state"),
    ErrorCode("policy_exists", 409, "a policy of that name exists already"),
    ErrorCode("pretraining_exists", 409, "a pre-training job for that policy name exists already"),
    ErrorCode("stage_conflict", 409, "another stage took that number first; retry"),
    ErrorCode("idempotency_in_progress", 409, "a request with this Idempotency-Key is still running; retry"),
    ErrorCode("stage_finished", 409, "the stage has finished and cannot be cancelled"),
    ErrorCode("body_too_large", 413, "the body is over the size limit"),
    ErrorCode("too_large", 413, "the dataset unpacks to more than the limit"),
    ErrorCode("unsupported_media_type", 415, "the Content-Type is not one the route takes"),
    ErrorCode("unsupported_format", 415, "the uploaded file is not of a format the route takes"),
    ErrorCode("validation_error", 422, "a field is missing or invalid; the message names it"),
    ErrorCode("idempotency_key_reused", 422, "the Idempotency-Key was first sent with a different request"),
    ErrorCode("malformed_body", 422, "the body is not valid JSON or msgpack"),
    ErrorCode("missing_feature", 422, "the observation lacks a feature of the policy's schema"),
    ErrorCode("unknown_feature", 422, "the observation holds a feature the policy does not take"),
    ErrorCode("out_of_range", 422, "a number is beyond what the model computes in (float32)"),
    ErrorCode("bad_dtype", 422, "a feature has the wrong type"),
    ErrorCode("bad_shape", 422, "a feature has the wrong shape"),
    ErrorCode("bad_image", 422, "an image cannot be decoded"),
    ErrorCode("non_finite", 422, "values contain NaN or inf"),
    ErrorCode("non_finite_actions", 422, "the model's chunk for this observation is not finite"),
    ErrorCode("invalid_policy_config", 422, "a PolicyConfig or ClareConfig setting is rejected"),
    ErrorCode("invalid_checkpoint", 422, "the archive is not a loadable checkpoint or export"),
    ErrorCode("invalid_hyperparameters", 422, "a stage's ClareConfig overrides are rejected"),
    ErrorCode("schema_mismatch", 422, "the dataset's features differ from the policy's (the message: how)"),
    ErrorCode("corrupt_file", 422, "the dataset's files are unreadable or inconsistent"),
    ErrorCode("empty", 422, "the dataset has no episodes or an episode has no frames"),
    ErrorCode("unsafe_archive", 422, "the archive has path traversal, links or special files"),
    ErrorCode("nothing_learned", 422, "the policy has no ready stage to evaluate"),
    ErrorCode("not_simulatable", 422, "the policy's features are not a Meta-World observation"),
    ErrorCode("unknown_sim_task", 422, "a task is not a Meta-World task (the message lists those that are)"),
    ErrorCode("internal_error", 500, "a bug; the message names only the exception type"),
    ErrorCode(
        "registry_unavailable", 503, "the registry database cannot be reached right now; retry (Retry-After)"
    ),
    ErrorCode("queue_unavailable", 503, "the job queue cannot be reached"),
    ErrorCode("model_unavailable", 503, "the version cannot be loaded right now"),
    ErrorCode("inference_failed", 503, "the model raised on this observation; its batch-mates were answered"),
    ErrorCode("not_ready", 503, "the registry or store cannot be reached"),
)

BY_CODE = {entry.code: entry for entry in CATALOGUE}


def codes_for(status: int) -> list[ErrorCode]:
    """The catalogue's codes of one HTTP status, in catalogue order."""
    return [entry for entry in CATALOGUE if entry.status == status]
