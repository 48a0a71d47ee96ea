"""Datasets in the registry: an upload is recorded once it validated (by the API, or brought in by an
export archive), found again by its content, and listed."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.registry.models import Dataset
from service.registry.paging import EVERYTHING, Window

# What a dataset row says about its file, beside where it is stored and what it ignored.
FIELDS = ("sha256", "format", "filename", "tasks", "num_episodes", "num_frames", "size_bytes", "fps")


def create(
    session: Session,
    policy_id: int,
    *,
    sha256: str,
    format: str,
    filename: str,
    tasks: list[str],
    num_episodes: int,
    num_frames: int,
    size_bytes: int,
    fps: int,
    artifact_key: str,
    ignored_features: dict[str, str],
) -> Dataset:
    """A recorded dataset of ``policy_id``, its file stored at ``artifact_key`` (added and flushed; a
    second row of the same file for one policy is an IntegrityError)."""
    dataset = Dataset(
        policy_id=policy_id,
        sha256=sha256,
        format=format,
        filename=filename[:256],
        tasks=tasks,
        num_episodes=num_episodes,
        num_frames=num_frames,
        size_bytes=size_bytes,
        fps=fps,
        artifact_key=artifact_key,
        ignored_features=ignored_features,
    )
    session.add(dataset)
    session.flush()
    return dataset


def get(session: Session, policy_id: int, dataset_id: int) -> Dataset | None:
    """Dataset ``dataset_id`` if it belongs to ``policy_id``."""
    dataset = session.get(Dataset, dataset_id)
    return dataset if dataset is not None and dataset.policy_id == policy_id else None


def by_content(session: Session, policy_id: int, sha256: str) -> Dataset | None:
    """The policy's dataset of this exact file, if it was uploaded before."""
    return session.scalars(
        select(Dataset).where(Dataset.policy_id == policy_id, Dataset.sha256 == sha256)
    ).first()


def blob_in_use(session: Session, artifact_key: str) -> bool:
    """Whether any recorded dataset (of any policy) is stored at ``artifact_key``."""
    return session.scalars(select(Dataset.id).where(Dataset.artifact_key == artifact_key)).first() is not None


def listed(session: Session, policy_id: int, window: Window = EVERYTHING) -> list[Dataset]:
    """The policy's datasets in the order they were uploaded."""
    statement = select(Dataset).where(Dataset.policy_id == policy_id).order_by(Dataset.id)
    return list(session.scalars(window.apply(statement)))
