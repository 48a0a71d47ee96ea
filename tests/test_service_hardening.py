"""The API's defences outside the decoders: uploads refused before their body is read, trusted hosts,
security headers, server paths kept out of messages, and a registry outage answered with a retryable
503 while act keeps serving from what the process already holds."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy.exc import OperationalError

from service.app import create_app
from service.core.config import Settings
from service.core.errors import scrub_paths
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    make_api,
    post_scope,
)

STATE = [0.1, -0.2, 0.3, 0.0]


def _asgi_post(app: Any, path: str, headers: list[tuple[bytes, bytes]]) -> tuple[int, int]:
    """POST ``path`` straight through ASGI; the answer's status and how often the app pulled the body."""
    pulls = 0
    status = 0

    async def receive() -> dict[str, Any]:
        nonlocal pulls
        pulls += 1
        return {"type": "http.request", "body": b"x" * 1024, "more_body": pulls < 1000}

    async def send(message: dict[str, Any]) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]

    scope = post_scope(path, [(b"content-type", b"multipart/form-data; boundary=x"), *headers])
    asyncio.run(app(scope, receive, send))
    return status, pulls


@pytest.mark.parametrize(
    ("path", "role", "status"),
    [
        ("/v1/policies/arm/datasets", None, 401),
        ("/v1/policies/arm/datasets", "wrong", 401),
        ("/v1/policies/arm/datasets", "viewer", 403),
        ("/v1/policies/arm/datasets", "robot", 403),
        ("/v1/policies/import", "operator", 403),
        ("/v1/pretraining", "viewer", 403),
        ("/v1/pretraining", None, 401),
    ],
)
def test_an_upload_without_the_right_key_is_answered_before_its_body_is_read(
    api: Api, path: str, role: str | None, status: int
) -> None:
    if role is None:
        headers = []
    else:
        key = "not-a-key" if role == "wrong" else api.keys[role]
        headers = [(b"authorization", f"Bearer {key}".encode())]
    assert _asgi_post(api.app, path, headers) == (status, 0)


def test_an_authorised_upload_is_read(api: Api) -> None:
    headers = [(b"authorization", f"Bearer {api.keys['operator']}".encode())]
    status, pulls = _asgi_post(api.app, "/v1/policies/arm/datasets", headers)
    assert pulls > 0 and 400 <= status < 500  # read, then refused: there is no such policy


def test_untrusted_hosts_are_refused_and_every_answer_has_the_security_headers(settings: Settings) -> None:
    trusted = settings.model_copy(update={"trusted_hosts": "api.example.com, *.internal"})
    for api in make_api(trusted):
        ok = api.client.get("/healthz", headers={"Host": "api.example.com"})
        sub = api.client.get("/healthz", headers={"Host": "clare.internal:8000"})
        bad = api.client.get("/healthz", headers={"Host": "evil.example.org"})
        assert (ok.status_code, sub.status_code) == (200, 200)
        assert bad.status_code == 400 and bad.json()["error"]["code"] == "untrusted_host"
        for response in (ok, bad):
            assert response.headers["X-Content-Type-Options"] == "nosniff"
            assert response.headers["Cache-Control"] == "no-store"


def test_only_local_host_names_are_answered_by_default(settings: Settings) -> None:
    """A redirect or link built from the Host header can name no host a client made up."""
    default = Settings(data_dir=settings.data_dir)
    for api in make_api(default):
        for host in ("localhost", "localhost:8000", "127.0.0.1:8000", "[::1]:8000"):
            response = api.client.get("/healthz", headers={"Host": host})
            assert response.status_code == 200 and response.headers["Cache-Control"] == "no-store", host
        response = api.client.get("/healthz", headers={"Host": "whatever.example"})
        assert response.status_code == 400 and response.json()["error"]["code"] == "untrusted_host"


def test_development_answers_any_host_unless_told_otherwise(settings: Settings) -> None:
    assert Settings(data_dir=settings.data_dir, dev_no_auth=True).trusted_host_list == ["*"]
    told = Settings(data_dir=settings.data_dir, dev_no_auth=True, trusted_hosts="api.example.com")
    assert told.trusted_host_list == ["api.example.com"]


@pytest.mark.parametrize(
    ("message", "expected"),
    [
        (
            "Could not open '/srv/clare/tmp/upload-x/data/file-000.parquet'",
            "Could not open 'file-000.parquet'",
        ),
        ("/tmp/a/b.hdf5 cannot be read", "b.hdf5 cannot be read"),
        ("send application/json or application/msgpack", "send application/json or application/msgpack"),
        ("see GET /v1/policies/arm/stages", "see GET /v1/policies/arm/stages"),
        ("a/b/c is relative", "a/b/c is relative"),
    ],
)
def test_server_paths_are_scrubbed_from_messages(message: str, expected: str) -> None:
    assert scrub_paths(message) == expected


class _Down:
    """A session factory for a registry that cannot be reached."""

    def __call__(self) -> Any:
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))


@pytest.fixture
def outage_api(api: Api) -> Iterator[tuple[Api, Any]]:
    svc = api.app.state.services
    api.create_policy("arm", STATE_SCHEMA)
    yield api, svc


def test_a_registry_outage_is_a_retryable_503_and_act_keeps_serving(outage_api: tuple[Api, Any]) -> None:
    api, svc = outage_api
    body = {"observation": {"observation.state": STATE}, "task": "push", "seed": 1}
    before = api.request("POST", "/v1/policies/arm/act", role="robot", json=body)
    assert before.status_code == 200
    healthy = (svc.session_factory, svc.pool.session_factory, svc.pool.refresh_s)
    svc.session_factory = svc.pool.session_factory = _Down()
    svc.pool.refresh_s = 0.0  # every act asks the registry again, and finds it down
    try:
        during = api.request("POST", "/v1/policies/arm/act", role="robot", json=body)
        assert during.status_code == 200 and during.json()["actions"] == before.json()["actions"]
        svc.keys.ttl_s = 0.0  # the key cache has expired too: the key was admitted before, so it still is
        assert api.request("POST", "/v1/policies/arm/act", role="robot", json=body).status_code == 200
        listed = api.request("GET", "/v1/policies", role="viewer")
        assert listed.status_code == 503 and listed.headers["Retry-After"]
        assert listed.json()["error"]["code"] == "registry_unavailable"
        unknown = api.request("POST", "/v1/policies/other/act", role="robot", json=body)
        assert unknown.status_code == 503
        stranger = api.client.post(
            "/v1/policies/arm/act", json=body, headers={"Authorization": "Bearer never-seen"}
        )
        assert stranger.status_code == 503  # an unknown key is neither admitted nor called invalid
    finally:
        svc.session_factory, svc.pool.session_factory, svc.pool.refresh_s = healthy


def test_create_app_accepts_the_default_settings(settings: Settings) -> None:
    app = create_app(settings, migrate_db=True)
    assert app.state.services.settings.trusted_host_list == ["localhost", "127.0.0.1", "[::1]"]


def _stage_request(api: Api, dataset_id: int) -> Any:
    body = {"dataset_id": dataset_id, "hyperparameters": {}}
    return api.request("POST", "/v1/policies/arm/stages", role="operator", json=body)


def test_a_stage_request_that_loses_the_race_for_its_number_takes_the_next(
    api: Api, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.registry import stages
    from tests.test_worker_support import upload_task

    api.create_policy("arm", STATE_SCHEMA)
    dataset = upload_task(api, "arm", "push", 0, tmp_path)
    assert _stage_request(api, dataset).json()["index"] == 1
    real = stages.release_numbers
    stale = [True]

    def racing(session: Any, policy_id: int) -> Any:
        last, superseded = real(session, policy_id)
        if stale.pop() if stale else False:
            return last - 1, superseded  # read before the concurrent request's stage 1 committed
        return last, superseded

    monkeypatch.setattr(stages, "release_numbers", racing)
    second = _stage_request(api, dataset)
    assert second.status_code == 202 and second.json()["index"] == 2


def _send(api: Api, dataset: int, barrier: Any, answers: list[Any]) -> None:
    barrier.wait()
    answers.append(_stage_request(api, dataset))


@pytest.mark.parametrize("db", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_concurrent_stage_requests_for_one_policy_are_both_accepted_in_order(
    settings: Settings, tmp_path: Any, request: pytest.FixtureRequest, db: str
) -> None:
    import threading

    from tests.test_worker_support import upload_task

    if db == "postgres":
        settings = settings.model_copy(update={"database_url": request.getfixturevalue("postgres_url")})
    for api in make_api(settings):
        api.create_policy("arm", STATE_SCHEMA)
        dataset = upload_task(api, "arm", "push", 0, tmp_path)
        barrier = threading.Barrier(4)
        answers: list[Any] = []
        threads = [threading.Thread(target=_send, args=(api, dataset, barrier, answers)) for _ in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert [a.status_code for a in answers] == [202] * 4, [a.text for a in answers]
        assert sorted(a.json()["index"] for a in answers) == [1, 2, 3, 4]
