"""Meta-World v3 tasks: names, language instructions, named sequences and observation schemas.

Instructions are the only task signal a policy gets (CLARE routes without task labels), so they are
written to tell every pair of tasks apart, including near-twins such as push and push-back.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Literal

from clare.data import FeatureSchema

ObsMode = Literal["state", "rgb"]
OBS_MODES: tuple[str, ...] = ("state", "rgb")
GoalMode = Literal["visible", "hidden"]
GOAL_MODES: tuple[str, ...] = ("visible", "hidden")

STATE_DIM = 39  # Meta-World's observation: hand, gripper, objects, the previous frame of both, goal
PROPRIO_DIM = 4  # hand position (3) and gripper opening (1): all an rgb-mode policy may read
ACTION_DIM = 4  # hand displacement (3) and gripper effort (1), each in [-1, 1]
MAX_EPISODE_STEPS = 500
GOAL_DIMS = slice(36, 39)  # where the 39-dim state holds the goal position
CAMERAS: tuple[str, ...] = (
    "corner",
    "corner2",
    "corner3",
    "corner4",
    "topview",
    "behindGripper",
    "gripperPOV",
)


@dataclass(frozen=True)
class TaskSpec:
    """One Meta-World task: its short name (``hammer``), environment id and instruction."""

    name: str
    instruction: str

    @property
    def env_name(self) -> str:
        return f"{self.name}-v3"

    @property
    def expert_class_name(self) -> str:
        words = "".join(part.capitalize() for part in self.name.split("-"))
        return f"Sawyer{words.replace('PegInsertSide', 'PegInsertionSide')}V3Policy"


_INSTRUCTIONS: dict[str, str] = {
    "assembly": "pick up the ring and put it onto the peg",
    "basketball": "pick up the ball and dunk it into the basket",
    "bin-picking": "pick the puck from the left bin and place it in the right bin",
    "box-close": "pick up the lid and close the box with it",
    "button-press-topdown": "press the button down from the top",
    "button-press-topdown-wall": "press the button down from the top behind the wall",
    "button-press": "press the button on the front of the box",
    "button-press-wall": "press the button on the front of the box behind the wall",
    "coffee-button": "press the button on the coffee machine",
    "coffee-pull": "pull the mug away from the coffee machine",
    "coffee-push": "push the mug under the coffee machine",
    "dial-turn": "turn the dial a half rotation",
    "disassemble": "lift the ring off the peg",
    "door-close": "close the door by pushing it shut",
    "door-lock": "turn the door lock down to lock it",
    "door-open": "open the door by pulling its handle",
    "door-unlock": "turn the door lock to unlock it",
    "drawer-close": "push the drawer closed",
    "drawer-open": "pull the drawer open",
    "faucet-close": "turn the faucet handle to close the faucet",
    "faucet-open": "turn the faucet handle to open the faucet",
    "hammer": "pick up the hammer and hit the nail into the wall",
    "hand-insert": "move the gripper into the hole in the table",
    "handle-press-side": "press the handle down from the side",
    "handle-press": "press the handle down from the front",
    "handle-pull-side": "pull the handle up from the side",
    "handle-pull": "pull the handle up from the front",
    "lever-pull": "pull the lever up",
    "peg-insert-side": "pick up the peg and insert it into the hole from the side",
    "peg-unplug-side": "pull the peg out of the hole sideways",
    "pick-out-of-hole": "pick the peg up out of the hole in the table",
    "pick-place": "pick up the puck and place it at the goal",
    "pick-place-wall": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side": "slide the plate sideways back into the cabinet",
    "plate-slide-back": "slide the plate back into the cabinet",
    "plate-slide-side": "slide the plate sideways into the goal",
    "plate-slide": "slide the plate forward into the goal",
    "push-back": "push the puck backwards towards the robot to the goal",
    "push": "push the puck forward to the goal",
    "push-wall": "push the puck around the wall to the goal",
    "reach": "reach the goal position with the gripper",
    "reach-wall": "reach the goal position over the wall",
    "shelf-place": "pick up the puck and place it on the shelf",
    "soccer": "kick the ball into the goal",
    "stick-pull": "grasp the stick and pull the box with it",
    "stick-push": "grasp the stick and push the box with it",
    "sweep-into": "sweep the puck into the hole",
    "sweep": "sweep the puck off the edge of the table",
    "window-close": "slide the window closed",
    "window-open": "slide the window open",
}

TASKS: dict[str, TaskSpec] = {name: TaskSpec(name, text) for name, text in sorted(_INSTRUCTIONS.items())}

# Other wordings of the CW10 instructions, as a different operator might say them. They name the same
# tasks, so a policy should treat them as the task it learned (route alike, not flag them as novel).
REWORDINGS: dict[str, tuple[str, ...]] = {
    "hammer": ("grab the hammer and drive the nail into the wall", "use the hammer to knock the nail in"),
    "push-wall": ("push the puck past the wall to the target", "move the puck around the wall to the goal"),
    "faucet-close": ("rotate the faucet handle to shut the faucet", "close the tap by turning its handle"),
    "push-back": (
        "push the puck back towards the robot onto the goal",
        "slide the puck backwards to the target",
    ),
    "stick-pull": ("take the stick and use it to pull the box", "grab the stick and drag the box with it"),
    "handle-press-side": ("push the handle down from its side", "press down on the handle from the side"),
    "push": ("push the puck ahead to the goal", "slide the puck forward onto the target"),
    "shelf-place": ("pick the puck up and put it on the shelf", "place the puck onto the shelf"),
    "window-close": ("slide the window shut", "close the window by sliding it"),
    "peg-unplug-side": ("pull the peg sideways out of its hole", "unplug the peg from the hole to the side"),
}

# Continual World's CW10, the default continual sequence (as in DESIGN.md).
CW10: tuple[str, ...] = (
    "hammer",
    "push-wall",
    "faucet-close",
    "push-back",
    "stick-pull",
    "handle-press-side",
    "push",
    "shelf-place",
    "window-close",
    "peg-unplug-side",
)

# Pre-training tasks, all outside CW10 (the paper pre-trains on LIBERO-90, disjoint from its sequences),
# chosen among tasks whose scripted experts succeed reliably under action noise.
PRETRAIN: tuple[str, ...] = (
    "reach",
    "button-press",
    "button-press-topdown",
    "door-open",
    "drawer-open",
    "drawer-close",
    "window-open",
    "plate-slide",
    "coffee-button",
    "handle-pull",
    "faucet-open",
    "lever-pull",
)

# Every task outside CW10 whose scripted expert succeeded in at least 19 of 20 noisy attempts
# (action noise 0.1, 500 steps; `clare bench experts` measures it): the strong base's pre-training set.
# handle-pull-side and soccer (17 of 20) are left out.
PRETRAIN_ALL: tuple[str, ...] = (
    "assembly",
    "basketball",
    "bin-picking",
    "box-close",
    "button-press",
    "button-press-topdown",
    "button-press-topdown-wall",
    "button-press-wall",
    "coffee-button",
    "coffee-pull",
    "coffee-push",
    "dial-turn",
    "disassemble",
    "door-close",
    "door-lock",
    "door-open",
    "door-unlock",
    "drawer-close",
    "drawer-open",
    "faucet-open",
    "hand-insert",
    "handle-press",
    "handle-pull",
    "lever-pull",
    "peg-insert-side",
    "pick-out-of-hole",
    "pick-place",
    "pick-place-wall",
    "plate-slide",
    "plate-slide-back",
    "plate-slide-back-side",
    "plate-slide-side",
    "reach",
    "reach-wall",
    "stick-push",
    "sweep",
    "sweep-into",
    "window-open",
)

# Same-scene twins: two tasks in one scene whose actions conflict (open/close, press/pull, push/pull),
# so that with the goal hidden their instructions are what tells them apart (issue 24).
TWIN_PAIRS: tuple[tuple[str, str], ...] = (
    ("faucet-open", "faucet-close"),
    ("window-open", "window-close"),
    ("drawer-open", "drawer-close"),
    ("door-lock", "door-unlock"),
    ("handle-press", "handle-pull"),
    ("handle-press-side", "handle-pull-side"),
    ("door-open", "door-close"),
    ("plate-slide", "plate-slide-back"),
    ("plate-slide-side", "plate-slide-back-side"),
    ("coffee-push", "coffee-pull"),
    ("stick-push", "stick-pull"),
    ("push", "push-back"),
)
TWIN_TASKS: frozenset[str] = frozenset(name for pair in TWIN_PAIRS for name in pair)

# The twins sequence (issue 24): the five twin pairs whose goal follows from the scene, so they stay
# solvable with the goal hidden (their scripted experts never read the goal), each pair's members
# adjacent, the one that undoes the other second. All five are kept rather than picking the pairs a
# per-task reference solves best: the per-task reference is one of the benchmark's rows, so a pair the
# policy cannot learn shows there as a low ceiling instead of being chosen away.
TWINS: tuple[str, ...] = (
    "drawer-open",
    "drawer-close",
    "window-open",
    "window-close",
    "faucet-open",
    "faucet-close",
    "door-lock",
    "door-unlock",
    "handle-press",
    "handle-pull",
)

# The twins base's pre-training set: the reliable tasks (PRETRAIN_ALL) that are neither member of any
# twin pair, so the base knows no task of the twins sequence and no near-twin of one.
PRETRAIN_TWINS: tuple[str, ...] = tuple(name for name in PRETRAIN_ALL if name not in TWIN_TASKS)

SEQUENCES: dict[str, tuple[str, ...]] = {
    "cw10": CW10,
    "pretrain": PRETRAIN,
    "pretrain-all": PRETRAIN_ALL,
    "twins": TWINS,
    "pretrain-twins": PRETRAIN_TWINS,
}


def get_task(name: str) -> TaskSpec:
    """The task of a short name or a Meta-World id (``hammer`` or ``hammer-v3``)."""
    key = name.strip().removesuffix("-v3")
    if key in TASKS:
        return TASKS[key]
    close = difflib.get_close_matches(key, list(TASKS), n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else f"; known tasks: {', '.join(TASKS)}"
    raise ValueError(f"unknown Meta-World task {name!r}{hint}")


def get_sequence(name_or_tasks: str) -> list[TaskSpec]:
    """A named sequence (``cw10``, ``pretrain``) or a comma-separated list of task names."""
    key = name_or_tasks.strip().lower()
    if key in SEQUENCES:
        return [TASKS[name] for name in SEQUENCES[key]]
    names = [part for part in (p.strip() for p in name_or_tasks.split(",")) if part]
    if not names:
        raise ValueError(f"empty task sequence {name_or_tasks!r}; named sequences: {', '.join(SEQUENCES)}")
    tasks = [get_task(name) for name in names]
    if len({task.name for task in tasks}) != len(tasks):
        raise ValueError(f"task sequence {name_or_tasks!r} names a task twice")
    return tasks


@dataclass(frozen=True)
class ObsConfig:
    """What a policy observes: the full Meta-World state, or cameras plus proprioception only.

    ``image_size`` is (height, width) for every camera; ``cameras`` are Meta-World camera names.
    ``goal="hidden"`` zeroes the goal position in the state, as Meta-World's partially observable
    environments do, so a task's goal must follow from the scene and the instruction; the scripted
    experts still read the full state.
    """

    mode: ObsMode = "state"
    cameras: tuple[str, ...] = ("corner3",)
    image_size: tuple[int, int] = (64, 64)
    goal: GoalMode = "visible"

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if self.mode not in OBS_MODES:
            raise ValueError(f"observation mode must be one of {OBS_MODES}, got {self.mode!r}")
        if self.goal not in GOAL_MODES:
            raise ValueError(f"goal must be one of {GOAL_MODES}, got {self.goal!r}")
        if self.mode == "rgb":
            if not self.cameras:
                raise ValueError("rgb observations need at least one camera")
            unknown = [cam for cam in self.cameras if cam not in CAMERAS]
            if unknown:
                raise ValueError(f"unknown camera(s) {unknown}; Meta-World cameras: {', '.join(CAMERAS)}")
            if len(set(self.cameras)) != len(self.cameras):
                raise ValueError(f"camera listed twice in {self.cameras}")
            if len(self.image_size) != 2 or min(self.image_size) < 8:
                raise ValueError(
                    f"image_size must be (height, width) of at least 8 pixels, got {self.image_size}"
                )

    @property
    def schema(self) -> FeatureSchema:
        """The feature schema a policy for these observations is built with."""
        if self.mode == "state":
            return FeatureSchema(state_dim=STATE_DIM, action_dim=ACTION_DIM)
        size = (int(self.image_size[0]), int(self.image_size[1]))
        return FeatureSchema(
            state_dim=PROPRIO_DIM, action_dim=ACTION_DIM, cameras={cam: size for cam in self.cameras}
        )


def feature_schema(obs: ObsConfig | str) -> FeatureSchema:
    """The feature schema of an observation mode (a mode name takes the default cameras and size)."""
    config = obs if isinstance(obs, ObsConfig) else ObsConfig(mode=obs)  # type: ignore[arg-type]
    return config.schema
