"""Which simulated rollouts an evaluation of a policy version runs: r[n][m] for every task n learned by
stage m at the latest. The API checks a request with it before queueing, the worker plans with it again.

Only tasks that exist in the Meta-World registry can be simulated, and only a policy whose features
are a Meta-World observation (the full state, or cameras plus proprioception) can act in it. A policy
whose state is split over several keys (LeRobot's ``observation.state`` + ``observation.environment_state``)
is one when the keys' sizes add up, in order, to the simulator's state: the policy batch holds the
keys' concatenation, so key k reads the simulator's values from the sum of the sizes before it on.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from sqlalchemy.orm import Session

from clare.data import FeatureSchema
from clare.sim.tasks import REWORDINGS, TASKS, ObsConfig, TaskSpec
from clare_client.protocol import StageStatus
from service.registry import stages
from service.registry.models import Policy
from service.registry.versions import VersionNotFound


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


def _normal(text: str) -> str:
    """Case, surrounding space, repeated spaces and trailing punctuation do not change a task's name."""
    return " ".join(text.lower().split()).rstrip(".!")


_BY_NAME = {
    _normal(text): spec for spec in TASKS.values() for text in (spec.name, spec.env_name, spec.instruction)
}
_BY_NAME.update({_normal(text): TASKS[name] for name, texts in REWORDINGS.items() for text in texts})


def sim_task(task: str) -> TaskSpec | None:
    """The Meta-World task a dataset's task string names: its name (``hammer``), environment id
    (``hammer-v3``), instruction or one of its rewordings, in any case, with or without a final period."""
    return _BY_NAME.get(_normal(task))


def accepted_tasks(unknown: list[str]) -> str:
    """What the unknown_sim_task 422 says is accepted: the forms, the closest matches of each unknown
    task string, and every task name."""
    hints = []
    for task in unknown:
        close = difflib.get_close_matches(_normal(task), list(_BY_NAME), n=2, cutoff=0.6)
        if close:
            hints.append(f"{task!r} is closest to {' or '.join(repr(c) for c in close)}")
    names = ", ".join(sorted(TASKS))
    return (
        f"accepted: a Meta-World task name, its -v3 id or its instruction (any case); "
        f"{'; '.join(hints) + '; ' if hints else ''}the tasks: {names}"
    )


def sim_observation(schema: FeatureSchema) -> ObsConfig | None:
    """The Meta-World observation a policy with ``schema`` was built for, or None. Split state keys
    count by their concatenation (``FeatureSchema.joined``)."""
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
    return obs if obs.schema == schema.joined else None


def not_simulatable(name: str, schema: FeatureSchema) -> str:
    """Why a policy with ``schema`` cannot act in the simulator: what it reads, what the simulator
    gives, with how the state keys add up."""
    state, rgb = ObsConfig("state").schema, ObsConfig("rgb").schema
    cameras = (
        ", ".join(f"{cam} {h}x{w}" for cam, (h, w) in sorted(schema.cameras.items()))
        if schema.cameras
        else "no camera"
    )
    return (
        f"policy {name!r} reads a state of {schema.describe_state()}, {cameras} and "
        f"{schema.action_dim} action values; the simulator gives either a state of {state.state_dim} "
        f"values with no camera, or cameras of one size with {rgb.state_dim} proprioception values, "
        f"and takes {state.action_dim} action values (split state keys count by their sum, in order)"
    )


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
        raise EvaluationError("not_simulatable", not_simulatable(policy.name, schema))
    learned, unknown = [], []
    for stage, dataset in stages.with_datasets(session, policy.id, (StageStatus.READY,), up_to=version):
        index, tasks = stage.index, dataset.tasks
        specs = [sim_task(task) for task in tasks]
        unknown += [task for task, spec in zip(tasks, specs, strict=True) if spec is None]
        found = tuple(dict.fromkeys(spec for spec in specs if spec is not None))
        learned.append(LearnedTask(index, found))
    if unknown:
        raise EvaluationError(
            "unknown_sim_task",
            f"tasks {sorted(set(unknown))} are not Meta-World tasks, so they cannot be simulated; "
            + accepted_tasks(sorted(set(unknown))),
        )
    return EvaluationPlan(policy.id, version, obs, tuple(learned))
