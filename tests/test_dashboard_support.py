"""Shared pieces of the dashboard tests: a policy with two real stages, evaluations, act traffic and a
third stage still queued, built once per test module.

Holds fixtures and helpers only; the tests live in the other test_dashboard_* files."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.core.config import get_settings
from service.registry.models import Evaluation, Policy
from service.registry.session import session_scope
from tests.test_service_support import Api, make_api
from tests.test_worker_support import act, submit_stage, upload_task
from worker.pipeline import run_stage_job

# r[n][m] written for the taught policy: task 1 after stages 1 and 2, task 2 after stage 2.
SUCCESS = {(1, 1): 0.8, (1, 2): 0.6, (2, 2): 0.9}
ACT_CALLS = 4


def add_evaluations(api: Api, policy: str, success: dict[tuple[int, int], float], rollouts: int = 10) -> None:
    with session_scope(api.settings.database_url) as session:
        row = session.query(Policy).filter_by(name=policy).one()
        for (n, m), rate in success.items():
            session.add(
                Evaluation(
                    policy_id=row.id,
                    task=f"task {n - 1}",
                    task_index=n,
                    stage_index=m,
                    success_rate=rate,
                    rollouts=rollouts,
                )
            )


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """Policy 'arm': stages 1 and 2 learned by the worker pipeline (called directly), the success
    matrix above, a few act calls, and stage 3 queued."""
    root = tmp_path_factory.mktemp("dashboard")
    with pytest.MonkeyPatch.context() as patch:
        for name in list(os.environ):
            if name.startswith("CLARE_") and not name.startswith("CLARE_TEST_"):
                patch.delenv(name)
        patch.setenv("CLARE_DATA_DIR", str(root / "clare"))
        get_settings.cache_clear()
        settings = get_settings()
        settings.ensure_dirs()
        for api in make_api(settings):
            api.create_policy("arm", description="learns <two> tasks & keeps them")
            api.create_policy("idle")
            stages = [
                submit_stage(api, "arm", upload_task(api, "arm", f"task {i}", i, root / f"data-{i}"))["id"]
                for i in range(2)
            ]
            outcome = run_stage_job(stages[0], api.settings, store=api.store)
            assert outcome.finished == {stages[0]: "ready", stages[1]: "ready"}
            add_evaluations(api, "arm", SUCCESS)
            api.wait_served("arm", 2)
            for seed in range(ACT_CALLS):
                act(api, "arm", seed=seed)
            submit_stage(api, "arm", upload_task(api, "arm", "task 2", 2, root / "data-2"))
            yield api
        get_settings.cache_clear()


def artifacts_dir() -> Path:
    """Where tests keep files for people to look at (gitignored)."""
    path = Path(__file__).resolve().parents[1] / "test-artifacts"
    path.mkdir(exist_ok=True)
    return path
