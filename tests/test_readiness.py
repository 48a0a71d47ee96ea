"""/readyz: a status for anyone, the reasons and counts for a key that may read; where jobs go to
workers (the Celery queue), ready only while every job queue has a live worker connected to its
broker, degraded while a dead or disconnected worker's queues are still covered by others."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from service.core.config import Settings
from service.jobs.queue import JOB_QUEUES, CeleryQueue
from service.registry import workers
from service.registry.models import WorkerHeartbeat
from service.registry.session import session_scope
from tests.test_service_support import Api, make_api
from tests.test_service_support import api_fixture as api_fixture  # noqa: F401  (fixture)

HEARTBEAT_S = 5.0


@pytest.fixture
def celery_api(settings: Settings) -> Iterator[Api]:
    """The app of a deployment whose jobs go to workers (nothing is sent in these tests)."""
    yield from make_api(settings, queue=CeleryQueue(settings))


def _beat(api: Api, name: str, queues: list[str], connected: bool = True, age_s: float = 0.0) -> None:
    now = time.time()
    with session_scope(api.settings.database_url) as session:
        workers.beat(
            session, name, pid=1, queues=queues, connected=connected, started_at=now - 60, now=now - age_s
        )


def _message(response) -> str:  # type: ignore[no-untyped-def]
    assert response.status_code == 503, response.text
    body = response.json()["error"]
    assert body["code"] == "not_ready"
    return body["message"]


def test_anyone_gets_the_status_and_only_a_reader_the_counts(api: Api) -> None:
    api.create_policy("arm")
    assert api.client.get("/readyz").json() == {"status": "ready"}
    for headers in (api.auth("robot"), {"Authorization": "Bearer not-a-key"}, {"Authorization": "Basic x"}):
        response = api.client.get("/readyz", headers=headers)
        assert response.status_code == 200 and response.json() == {"status": "ready"}
    for role in ("viewer", "operator", "admin"):
        assert api.request("GET", "/readyz", role=role).json() == {
            "status": "ready",
            "problems": [],
            "policies": 1,
        }


def test_a_503_tells_only_a_reader_why(api: Api) -> None:
    policy = api.create_policy("arm")
    api.store.delete(policy["base_artifact"])
    assert "arm" not in _message(api.client.get("/readyz"))
    assert "arm" not in _message(api.request("GET", "/readyz", role="robot"))
    assert "'arm': base checkpoint missing" in _message(api.request("GET", "/readyz", role="viewer"))


def test_with_workers_ready_needs_a_live_connected_consumer_of_every_queue(celery_api: Api) -> None:
    api = celery_api
    reasons = _message(api.request("GET", "/readyz", role="viewer"))
    assert all(f"no live worker consumes the {q!r} queue" in reasons for q in JOB_QUEUES)
    assert "queue" not in _message(api.client.get("/readyz"))

    _beat(api, "train@a", ["stages", "pretraining"])
    assert "'evaluations'" in _message(api.request("GET", "/readyz", role="viewer"))
    _beat(api, "cpu@b", ["evaluations", "stages"])
    assert api.client.get("/readyz").json() == {"status": "ready"}
    body = api.request("GET", "/readyz", role="viewer").json()
    assert [(w["name"], w["state"]) for w in body["workers"]] == [("cpu@b", "live"), ("train@a", "live")]

    # A third worker lost its broker: the others cover every queue, so degraded, not unready.
    _beat(api, "spare@c", ["stages"], connected=False)
    assert api.client.get("/readyz").json() == {"status": "degraded"}
    body = api.request("GET", "/readyz", role="viewer").json()
    assert body["problems"] == ["worker spare@c is disconnected (last heartbeat 0 s ago)"]

    # The training worker stopped beating three intervals ago: nothing consumes pre-training.
    _beat(api, "train@a", ["stages", "pretraining"], age_s=3 * HEARTBEAT_S + 1)
    reasons = _message(api.request("GET", "/readyz", role="viewer"))
    assert "no live worker consumes the 'pretraining' queue" in reasons
    assert "worker train@a is dead" in reasons and "'stages'" not in reasons

    # Stopped on purpose (the row deleted) or gone for an hour: no longer expected.
    with session_scope(api.settings.database_url) as session:
        workers.forget(session, "spare@c")
    _beat(api, "train@a", ["stages", "pretraining"], age_s=workers.FORGET_S + 1)
    reasons = _message(api.request("GET", "/readyz", role="viewer"))
    assert "train@a" not in reasons and "spare@c" not in reasons
    _beat(api, "cpu@b", ["evaluations", "stages", "pretraining"])
    assert api.client.get("/readyz").json() == {"status": "ready"}
    with session_scope(api.settings.database_url) as session:
        assert sorted(
            session.scalars(WorkerHeartbeat.__table__.select().with_only_columns(WorkerHeartbeat.name))
        ) == ["cpu@b"]  # the hour-old row went with the next heartbeat
