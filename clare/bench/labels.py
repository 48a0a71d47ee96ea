"""How results files and reports name a run's method: the registered name, with er_bounded's buffer
size (``er_bounded_1``), and today's name for names older results files carry.

It imports nothing heavy, so reports read results without loading torch.
"""

from __future__ import annotations

BOUNDED_REPLAY_EPISODES = 5  # er_bounded keeps this many demonstrations of each earlier task by default
LEGACY_NAMES = {"per_task_ft": "per_task_ref"}  # names older results files carry


def canonical_name(name: str) -> str:
    """A method's registered name, for names older results files carry too."""
    return LEGACY_NAMES.get(name, name)


def method_label(name: str, replay_episodes: int | None) -> str:
    """How reports name a run's method: er_bounded carries its buffer size (er_bounded_1)."""
    if name == "er_bounded":
        return f"er_bounded_{replay_episodes if replay_episodes is not None else BOUNDED_REPLAY_EPISODES}"
    return canonical_name(name)
