"""Pre-training jobs: a new base policy from uploaded datasets, for a robot whose features match no
base. The datasets are read and checked here, before the job is queued; a worker trains the base
(stage 0, as ``clare pretrain`` does), reporting progress, and creates the policy at version 0."""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, File, Form, UploadFile, status
from sqlalchemy.orm import Session

from clare.data.archive import archive_kind
from service.api.deps import Admin, PathId, ServicesDep, SessionDep, Viewer, audit
from service.api.openapi import multipart_example
from service.api.uploads import dataset_format, json_form_object, read_limits, receive
from service.core.errors import ApiError
from service.jobs.pretraining import PlanError, PretrainingPlan, StoredDataset, check_plan
from service.registry import jobs, policies
from service.registry.jobs import JobKind
from service.registry.models import Job
from service.registry.transitions import Progress
from service.schemas.common import READ_ERRORS, SEED_MAX, error_responses
from service.schemas.policies import NAME_PATTERN
from service.schemas.pretraining import PretrainingDataset, PretrainingOut
from service.schemas.records import ProgressOut

router = APIRouter(prefix="/v1/pretraining", tags=["pretraining"])
log = logging.getLogger("clare.service.pretraining")


def _check_name(session: Session, name: str) -> None:
    if policies.by_name(session, name) is not None:
        raise ApiError(409, "policy_exists", f"a policy named {name!r} already exists")
    pending = jobs.unfinished(session, JobKind.PRETRAINING)
    if any(job.params.get("plan", {}).get("name") == name for job in pending):
        raise ApiError(409, "pretraining_exists", f"a pre-training job for {name!r} is under way")


def _suffix(filename: str) -> str:
    if dataset_format(filename) == "hdf5":
        return ".hdf5"
    return ".zip" if archive_kind(Path(filename.lower())) == "zip" else ".tar.gz"


def _receive(file: UploadFile, directory: Path, suffix: str) -> Path:
    """The upload in ``directory`` under a name with the suffix it is read by."""
    directory.mkdir()
    received = receive(file, directory)
    return received.path.rename(received.path.with_name(f"dataset{suffix}"))


def _out(job: Job) -> PretrainingOut:
    plan = PretrainingPlan.from_dict(job.params["plan"])
    return PretrainingOut(
        job_id=job.id,
        policy=plan.name,
        status=job.status,
        progress=ProgressOut(**asdict(Progress.from_dict(job.progress, job.status))),
        feature_schema=job.params["feature_schema"],
        settings=plan.settings,
        datasets=[PretrainingDataset(**d) for d in job.params["datasets"]],
        error=job.error,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=PretrainingOut,
    summary="Pre-train a new base policy from datasets",
    description="For a robot whose feature schema matches no base. Multipart: `name` (the policy to "
    "create), one or more `files` (LeRobot v3 archives or HDF5, of one schema), and the settings of "
    "`clare pretrain`: `preset`, `steps`, `batch_size`, `lr`, `seed`, `obs` (`state` ignores cameras, "
    "`rgb` uses them), `state_keys` (comma-separated observation.* keys of the state, in order). The "
    "datasets are read and checked now; a worker trains and then creates the policy at version 0, "
    "wrapped with `clare_preset`/`clare_overrides`. Follow it at `GET /v1/pretraining/{job_id}`.",
    responses=error_responses(
        401,
        403,
        409,
        413,
        415,
        422,
        503,
        invalid=(
            "idempotency_key_reused",
            "invalid_policy_config",
            "schema_mismatch",
            "corrupt_file",
            "empty",
            "unsafe_archive",
        ),
    ),
    openapi_extra=multipart_example(
        "a state-only base for a new arm from two datasets",
        name="arm-7",
        files=["pick.tar.gz (binary)", "place.tar.gz (binary)"],
        preset="tiny",
        steps="3000",
        obs="state",
        state_keys="observation.state,observation.environment_state",
    ),
)
def start_pretraining(
    session: SessionDep,
    svc: ServicesDep,
    principal: Admin,
    name: str = Form(pattern=NAME_PATTERN, description="The new policy's name: URL-safe, unique."),
    files: list[UploadFile] = File(description="The datasets: LeRobot v3 archives or HDF5 files."),
    description: str = Form("", max_length=2000),
    preset: Literal["tiny", "small", "paper"] = Form("tiny"),
    overrides: str = Form("{}", description="JSON object of PolicyConfig fields."),
    clare_preset: Literal["small", "paper"] = Form("small"),
    clare_overrides: str = Form("{}", description="JSON object of ClareConfig fields."),
    obs: Literal["state", "rgb"] = Form("state"),
    state_keys: str = Form("", description="Comma-separated observation.* keys; empty: observation.state."),
    steps: int = Form(3000, ge=1, le=1_000_000),
    batch_size: int = Form(64, ge=1, le=4096),
    lr: float = Form(3e-4, gt=0, le=1.0),
    seed: int = Form(0, ge=0, le=SEED_MAX),
    checkpoint_every: int = Form(500, ge=1),
) -> PretrainingOut:
    _check_name(session, name)
    draft = PretrainingPlan(
        name=name,
        datasets=(),
        description=description,
        preset=preset,
        overrides=json_form_object("overrides", overrides),
        clare_preset=clare_preset,
        clare_overrides=json_form_object("clare_overrides", clare_overrides),
        obs=obs,
        state_keys=tuple(key.strip() for key in state_keys.split(",") if key.strip()),
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        checkpoint_every=checkpoint_every,
    )
    names = [(file.filename or f"dataset-{i}")[:256] for i, file in enumerate(files)]
    suffixes = [_suffix(filename) for filename in names]
    scratch = Path(tempfile.mkdtemp(prefix="pretrain-", dir=svc.settings.scratch_dir))
    try:
        paths = [
            _receive(file, scratch / str(i), suffix)
            for i, (file, suffix) in enumerate(zip(files, suffixes, strict=True))
        ]
        try:
            checked = check_plan(draft, paths, names, scratch, read_limits(svc.settings))
        except PlanError as error:
            raise ApiError(422, "invalid_policy_config", str(error)) from error
        stored = tuple(
            StoredDataset(svc.store.put_file(path), filename, suffix)
            for path, filename, suffix in zip(paths, names, suffixes, strict=True)
        )
        plan = draft.with_datasets(stored)
        params = {
            "plan": plan.to_dict(),
            "feature_schema": checked.schema.to_dict(),
            "datasets": checked.summaries,
        }
        job = jobs.create(session, JobKind.PRETRAINING, params)
        audit(session, principal, "pretraining.create", f"pretraining/{job.id}", policy=name)
        session.commit()
    finally:
        for file in files:
            file.file.close()
        shutil.rmtree(scratch, ignore_errors=True)
    try:
        svc.queue.send_job(JobKind.PRETRAINING, job.id)
    except Exception as error:
        log.error("could not hand pre-training job %s to the worker: %s", job.id, error)
        jobs.fail(session, job.id, f"the job queue was unreachable: {error}")
        session.commit()
        raise ApiError(503, "queue_unavailable", f"the job queue is unreachable: {error}") from error
    return _out(job)


@router.get(
    "/{job_id}",
    response_model=PretrainingOut,
    summary="Follow a pre-training job",
    responses=READ_ERRORS,
)
def get_pretraining(job_id: PathId, session: SessionDep, _: Viewer) -> PretrainingOut:
    job = jobs.get(session, job_id, JobKind.PRETRAINING)
    if job is None:
        raise ApiError(404, "unknown_pretraining", f"there is no pre-training job {job_id}")
    return _out(job)
