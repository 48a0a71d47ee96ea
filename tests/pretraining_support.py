"""A service whose queue runs jobs at once in threads (the worker's functions, no Celery), and the
datasets of a robot that matches no base: a 5-value proprioceptive state plus a 3-value environment
state, a camera stored as AV1 video, 2 actions."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from clare.data import EpisodeDataset
from service.core.config import Settings
from service.registry.jobs import JobKind
from tests.lerobot_video import camera_dataset, video_dataset
from tests.test_data_video import add_state_key
from tests.test_service_support import Api, make_api

ENV = "observation.environment_state"


class ThreadQueue:
    """Runs each stage and pre-training job in a thread as soon as it is queued."""

    workers_expected = False  # it runs the jobs itself

    def __init__(self) -> None:
        self.settings: Settings | None = None
        self.store: object = None
        self.threads: list[threading.Thread] = []

    def _run(self, target: object, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, kwargs={"store": self.store}, daemon=True)
        thread.start()
        self.threads.append(thread)

    def send_stage(self, stage_id: int) -> None:
        from worker.pipeline import run_stage_job

        self._run(run_stage_job, stage_id, self.settings)

    def send_job(self, kind: JobKind, job_id: int) -> None:
        from worker.pretraining import run_pretraining_job

        if kind != JobKind.PRETRAINING:
            raise RuntimeError("no simulator here")
        self._run(run_pretraining_job, job_id, self.settings)

    def join(self) -> None:
        for thread in self.threads:
            thread.join(timeout=120)


def threaded_api(settings: Settings) -> Iterator[Api]:
    for api in make_api(settings):
        queue = ThreadQueue()
        queue.settings, queue.store = api.settings, api.store
        api.app.state.services.queue = queue
        api.queue = queue  # type: ignore[assignment]
        yield api
        queue.join()


def new_robot_dataset(
    root: Path, episodes: int = 2, length: int = 12, seed: int = 0, state_dim: int = 5
) -> Path:
    """A LeRobot v3 dataset of the new robot at ``root``."""
    dataset: EpisodeDataset = camera_dataset((length,) * episodes, {"front": (32, 32)}, state_dim=state_dim)
    rng = np.random.default_rng(seed)
    for episode in dataset.episodes:
        episode.action[:] = np.tanh(episode.state[:, :2])
    video_dataset(dataset, root)
    add_state_key(root, ENV, rng.normal(size=(episodes * length, 3)).astype(np.float32))
    return root
