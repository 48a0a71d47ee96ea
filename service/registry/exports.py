"""Export archives: any version of a policy (base + stages 1..n) as one .tar.gz another service imports.

The archive is ``clare.continual.checkpoint``'s export directory (``base/``, ``stages/<n>/``,
``export.json`` with every file's sha256) plus what the registry knows: the policy's name,
description and configuration, each stage's record, hyperparameters and timings, and the dataset
each stage learned (the uploaded file itself, under ``datasets/``), so an imported policy is whole:
it serves the same chunks, shows the same history, and can keep learning. Evaluation results are
measurements of the source service and stay there.
"""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from clare.continual.config import ClareConfig
from clare.continual.errors import CheckpointError
from clare.continual.export import EXPORT_NAME, write_export
from clare.continual.record import StageRecord
from clare.data.archive import archive_kind
from clare_client.protocol import StageStatus
from service.registry import datasets, policies, stages
from service.registry.datasets import FIELDS
from service.registry.models import Dataset, Policy
from service.registry.modules import record_stage_modules
from service.registry.versions import version_artifacts
from service.store.base import ArtifactStore
from service.store.manifest import materialize, put_directory


class ExportError(ValueError):
    """An archive that is not a loadable, consistent export."""


def export_filename(policy: str, version: int) -> str:
    return f"{policy}-v{version}.clare.tar.gz"


def build_export(session: Session, store: ArtifactStore, policy: Policy, version: int, scratch: Path) -> Path:
    """Write version ``version`` of ``policy`` as a .tar.gz under ``scratch``; VersionNotFound if the
    policy has no such ready version."""
    artifacts = version_artifacts(session, policy, version)
    rows = stages.with_datasets(session, policy.id, (StageStatus.READY,), up_to=version)
    cache = scratch / "cache"
    base_dir = materialize(store, artifacts.base, cache)
    stage_dirs = [materialize(store, key, cache) for key in artifacts.stages]
    content = scratch / "export"
    described = []
    for stage, dataset in rows:
        file = f"datasets/{dataset.sha256}{_suffix(dataset)}"
        target = content / file
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with store.open(dataset.artifact_key) as source, target.open("wb") as out:
                shutil.copyfileobj(source, out, 1 << 20)
        described.append(
            {
                "index": stage.index,
                "hyperparameters": stage.hyperparameters,
                "config": stage.config.to_dict(),
                "record": stage.record,
                "timings": stage.timings,
                "dataset": {
                    **{field: getattr(dataset, field) for field in FIELDS},
                    "ignored_features": dataset.ignored_features,
                    "file": file,
                },
            }
        )
    content.mkdir(exist_ok=True)
    metadata = {
        "policy": {"name": policy.name, "description": policy.description},
        "stages": described,
    }
    write_export(base_dir, stage_dirs, content, metadata)
    archive = scratch / export_filename(policy.name, version)
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(content, arcname="export")
    return archive


def _suffix(dataset: Dataset) -> str:
    if dataset.format == "hdf5":
        return ".hdf5"
    return ".zip" if archive_kind(Path(dataset.filename.lower())) == "zip" else ".tar.gz"


def export_root(extracted: Path) -> Path | None:
    """The export directory of an extracted archive (top level or one folder down), or None."""
    if (extracted / EXPORT_NAME).is_file():
        return extracted
    entries = [p for p in extracted.iterdir() if not p.name.startswith(".")]
    if len(entries) == 1 and entries[0].is_dir() and (entries[0] / EXPORT_NAME).is_file():
        return entries[0]
    return None


def import_export(
    session: Session, store: ArtifactStore, root: Path, name: str, description: str | None
) -> Policy:
    """Record the export at ``root`` as a new policy ``name`` at the export's version, with its stages,
    datasets and modules (added to the session, flushed, not committed). The model is loaded completely
    and every file checked against its recorded hash before anything is stored."""
    from clare.continual.checkpoint import read_export  # loads the model (torch): only an import asks

    try:
        model, manifest = read_export(root)
    except (CheckpointError, ValueError, KeyError, OSError, RuntimeError) as error:
        reason = str(error).replace(str(root), "export")  # never a server path in a message
        raise ExportError(f"the export does not load: {reason}") from error
    version = int(manifest["version"])
    metadata = manifest.get("metadata") or {}
    entries = _check_stages(metadata.get("stages"), version)
    if description is None:
        description = (metadata.get("policy") or {}).get("description", "")
    policy = policies.create(session, name, description, model, put_directory(store, root / "base"), version)
    imported: dict[str, int] = {}
    for entry in entries:
        info = entry["dataset"]
        if info["sha256"] not in imported:
            imported[info["sha256"]] = _import_dataset(session, store, root, policy.id, info)
        stage = stages.create_imported(
            session,
            policy_id=policy.id,
            index=entry["index"],
            dataset_id=imported[info["sha256"]],
            hyperparameters=entry.get("hyperparameters") or {},
            config=_configuration(policy, entry),
            record=entry["record"],
            timings=entry.get("timings") or {},
            artifact_key=put_directory(store, root / "stages" / str(entry["index"])),
        )
        session.flush()
        record_stage_modules(session, stage, StageRecord.from_dict(entry["record"]))
    return policy


def _configuration(policy: Policy, entry: dict[str, Any]) -> ClareConfig:
    """What the stage trained with: as the export says, or (an export from before stages kept it) the
    policy's configuration updated by the stage's hyperparameters."""
    try:
        if isinstance(entry.get("config"), dict):
            return ClareConfig.from_dict(entry["config"])
        return stages.configuration(policy, entry.get("hyperparameters") or {})
    except (ValueError, TypeError) as error:
        raise ExportError(f"stage {entry['index']} has an unreadable configuration: {error}") from error


def _check_stages(described: Any, version: int) -> list[dict[str, Any]]:
    numbers = (
        [s.get("index") for s in described if isinstance(s, dict)] if isinstance(described, list) else None
    )
    if numbers != list(range(1, version + 1)):
        raise ExportError(f"{EXPORT_NAME} must describe stages 1..{version}, in order")
    for stage in described:
        dataset = stage.get("dataset")
        if not isinstance(stage.get("record"), dict) or not isinstance(dataset, dict):
            raise ExportError(f"stage {stage['index']} of the export has no record or dataset")
        missing = [field for field in (*FIELDS, "file") if field not in dataset]
        if missing:
            raise ExportError(f"stage {stage['index']}'s dataset lacks {missing}")
        try:
            StageRecord.from_dict(stage["record"])
        except (TypeError, ValueError) as error:
            raise ExportError(f"stage {stage['index']} has an unreadable record: {error}") from error
    return described


def _import_dataset(
    session: Session, store: ArtifactStore, root: Path, policy_id: int, info: dict[str, Any]
) -> int:
    path = root / str(info["file"])
    if ".." in Path(str(info["file"])).parts or not path.is_file():
        raise ExportError(f"the export lacks the dataset file {info['file']}")
    key = store.put_file(path)
    if key != info["sha256"]:
        raise ExportError(f"{info['file']} is not the dataset {info['sha256']}")
    fields = {field: info[field] for field in FIELDS}
    return datasets.create(
        session, policy_id, artifact_key=key, ignored_features=info.get("ignored_features") or {}, **fields
    ).id
