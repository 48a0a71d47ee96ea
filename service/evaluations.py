"""Which simulated rollouts an evaluation of a policy version runs: r[n][m] for every task n learned by
stage m at the latest. The API checks a request with it before queueing, the worker plans with it again.

Only tasks that exist in the Meta-World registry can be simulated, and only a policy whose features
are a Meta-World observation (the full state, or cameras plus proprioception) can act in it.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from clare.data import FeatureSchema
from clare.sim.tasks import TASKS, ObsConfig, TaskSpec, get_task
from service.registry.lifecycle import StageStatus
from service.registry.models import Dataset, Policy, Stage
from service.versions import VersionNotFound

MAX_ROLLOUTS = 100


class EvaluationError(ValueError):
    """A request that cannot be evaluated, with an error code for the API."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class LearnedTask:
    """The Meta-World tasks of stage ``stage``'s dataset (usually one)."""

    stage: int
    tasks: tuple[TaskSpec, ...]

    @property
    def label(self) -> str:
        return ",".join(task.name for task in self.tasks)


@dataclass(frozen=True)
class EvaluationPlan:
    policy_id: int
    version: int
    obs: ObsConfig
    learned: tuple[LearnedTask, ...]


_BY_INSTRUCTION = {spec.instruction: spec for spec in TASKS.values()}


def sim_task(task: str) -> TaskSpec | None:
    """The Meta-World task a dataset's task string names: a task name (``hammer``) or its instruction."""
    if task.strip() in _BY_INSTRUCTION:
        return _BY_INSTRUCTION[task.strip()]
    try:
        return get_task(task)
    except ValueError:
        return None


def sim_observation(schema: FeatureSchema) -> ObsConfig | None:
    """The Meta-World observation a policy with ``schema`` was built for, or None."""
    if not schema.cameras:
        obs = ObsConfig(mode="state")
    else:
        sizes = set(schema.cameras.values())
        if len(sizes) != 1:
            return None
        try:
            obs = ObsConfig(mode="rgb", cameras=tuple(schema.cameras), image_size=next(iter(sizes)))
        except ValueError:
            return None
    return obs if obs.schema == schema else None


def plan_evaluation(session: Session, policy: Policy, version: int | None = None) -> EvaluationPlan:
    """The tasks learned up to ``version`` (default: the current one), each mapped to Meta-World."""
    version = policy.current_version if version is None else version
    if version < 1:
        raise EvaluationError("nothing_learned", f"policy {policy.name!r} has no ready stage to evaluate yet")
    if version > policy.current_version:
        missing = VersionNotFound.not_ready(policy.name, version, policy.current_version)
        raise EvaluationError(missing.code, missing.message)
    schema = FeatureSchema.from_dict(policy.feature_schema)
    obs = sim_observation(schema)
    if obs is None:
        raise EvaluationError(
            "not_simulatable",
            f"policy {policy.name!r} observes {schema.to_dict()}, which is not a Meta-World observation "
            f"(state_dim {ObsConfig('state').schema.state_dim}, or cameras of one size plus "
            f"proprioception of {ObsConfig('rgb').schema.state_dim})",
        )
    rows = session.execute(
        select(Stage.index, Dataset.tasks)
        .join(Dataset, Stage.dataset_id == Dataset.id)
        .where(Stage.policy_id == policy.id, Stage.status == StageStatus.READY, Stage.index <= version)
        .order_by(Stage.index)
    ).all()
    learned, unknown = [], []
    for index, tasks in rows:
        specs = [sim_task(task) for task in tasks]
        unknown += [task for task, spec in zip(tasks, specs, strict=True) if spec is None]
        found = tuple(dict.fromkeys(spec for spec in specs if spec is not None))
        learned.append(LearnedTask(index, found))
    if unknown:
        raise EvaluationError(
            "unknown_sim_task",
            f"tasks {sorted(set(unknown))} are not Meta-World tasks (by name or instruction), "
            "so they cannot be simulated",
        )
    return EvaluationPlan(policy.id, version, obs, tuple(learned))
