"""Pre-training a new base through the API: what a job is asked to do (``PretrainingPlan``, stored as
the job's params), checked when it is asked for, and read again by the worker that runs it.

The datasets are read with the plan's state keys and observation mode exactly as ``clare pretrain``
reads them, so a job that is accepted trains, and the new policy's feature schema is known up front.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clare.continual.config import ClareConfig
from clare.data.archive import ArchiveLimits
from clare.data.episodes import EpisodeDataset
from clare.data.schema import FeatureSchema
from clare.policy.configuration import PolicyConfig
from clare.policy.datasets import concatenate, select_observations

if TYPE_CHECKING:
    from clare.policy.training import TrainConfig

PRESETS = ("tiny", "small", "paper")
OBS_MODES = ("state", "rgb")


class PlanError(ValueError):
    """A setting the policy or CLARE configuration rejects (``invalid_policy_config``)."""


@dataclass(frozen=True)
class CheckedDatasets:
    """What reading a plan's datasets showed: the schema the new policy will have, and per file its
    size, tasks and ignored features (what the job's answer lists)."""

    schema: FeatureSchema
    summaries: list[dict[str, Any]]


@dataclass(frozen=True)
class StoredDataset:
    """An uploaded dataset file in the artifact store: its key, name and the suffix it is read with."""

    key: str
    filename: str
    suffix: str


@dataclass(frozen=True)
class PretrainingPlan:
    name: str
    datasets: tuple[StoredDataset, ...]
    description: str = ""
    preset: str = "tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    clare_preset: str = "small"
    clare_overrides: dict[str, Any] = field(default_factory=dict)
    obs: str = "state"
    state_keys: tuple[str, ...] = ()
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4
    seed: int = 0
    checkpoint_every: int = 500

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PretrainingPlan:
        values = dict(data)
        values["datasets"] = tuple(StoredDataset(**d) for d in data["datasets"])
        values["state_keys"] = tuple(data.get("state_keys") or ())
        return cls(**values)

    def with_datasets(self, datasets: tuple[StoredDataset, ...]) -> PretrainingPlan:
        return replace(self, datasets=datasets)

    def train_config(self) -> TrainConfig:
        """How the job trains the base: ``clare pretrain``'s loop with these settings."""
        from clare.policy.training import TrainConfig  # torch: only the worker that trains asks

        return TrainConfig(
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            seed=self.seed,
            checkpoint_every=self.checkpoint_every,
        )

    @property
    def settings(self) -> dict[str, Any]:
        """What the job response shows of the plan."""
        keys = ("preset", "overrides", "clare_preset", "clare_overrides", "obs", "state_keys", "steps")
        keys += ("batch_size", "lr", "seed", "checkpoint_every")
        return {key: getattr(self, key) for key in keys}


def read_datasets(
    paths: list[Path], plan: PretrainingPlan, workdir: Path, limits: ArchiveLimits | None = None
) -> list[EpisodeDataset]:
    """Each file read as the plan says: its state keys, and no camera decoded for ``obs`` state;
    ``limits`` bound what each may unpack and decode to (checked from what it declares)."""
    from clare.data.loading import load_dataset  # the readers' format libraries, once a file is read

    cameras = () if plan.obs == "state" else None
    keys = list(plan.state_keys) or None
    return [
        load_dataset(path, state_keys=keys, cameras=cameras, workdir=workdir, limits=limits) for path in paths
    ]


def training_dataset(datasets: list[EpisodeDataset], plan: PretrainingPlan) -> EpisodeDataset:
    """All episodes in one dataset of one schema (DatasetError naming the one that differs)."""
    return select_observations(concatenate(datasets), plan.obs)


def check_plan(
    plan: PretrainingPlan,
    paths: list[Path],
    names: list[str],
    workdir: Path,
    limits: ArchiveLimits | None = None,
) -> CheckedDatasets:
    """Read the files at ``paths`` as the job will (within ``limits``) and check that the
    configurations accept them; DatasetError for the data, PlanError for a setting."""
    try:
        ClareConfig.preset(plan.clare_preset, **plan.clare_overrides)
    except (ValueError, TypeError) as error:
        raise PlanError(str(error)) from error
    datasets = read_datasets(paths, plan, workdir, limits)
    schema = training_dataset(datasets, plan).schema
    try:
        PolicyConfig.preset(plan.preset, schema, **plan.overrides)
    except (ValueError, TypeError) as error:
        raise PlanError(str(error)) from error
    summaries = [
        {
            "filename": name,
            "num_episodes": len(dataset.episodes),
            "num_frames": dataset.num_frames,
            "tasks": dataset.tasks,
            "ignored_features": dataset.ignored,
        }
        for name, dataset in zip(names, datasets, strict=True)
    ]
    return CheckedDatasets(schema, summaries)
