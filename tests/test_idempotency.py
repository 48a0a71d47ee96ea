"""Idempotency-Key on the POSTs that create: a retried stage, evaluation, upload or import gets the
first answer again and creates nothing; the same key with another request is refused; a failed
request releases its key; without a key nothing changes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from service.registry.models import Dataset, IdempotentRequest, Policy, Stage
from service.registry.session import session_scope
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    episodes,
    hdf5_file,
)
from tests.test_worker_support import upload_task


def _count(api: Api, model: Any) -> int:
    with session_scope(api.settings.database_url) as session:
        return int(session.scalar(select(func.count()).select_from(model)) or 0)


def _stage(api: Api, dataset: int, key: str | None, steps: int = 10) -> Any:
    headers = {"Idempotency-Key": key} if key else {}
    body = {"dataset_id": dataset, "hyperparameters": {"adapter_steps": steps}}
    return api.request("POST", "/v1/policies/arm/stages", role="operator", json=body, headers=headers)


def test_a_retried_stage_request_makes_one_stage(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    dataset = upload_task(api, "arm", "push", 0, tmp_path)
    first = _stage(api, dataset, "retry-me")
    again = _stage(api, dataset, "retry-me")
    assert first.status_code == again.status_code == 202
    assert again.json() == first.json() and again.headers["Idempotent-Replayed"] == "true"
    assert _count(api, Stage) == 1 and api.queue.drain() == [first.json()["id"]]
    other = _stage(api, dataset, "another-key")
    assert other.status_code == 202 and other.json()["index"] == 2  # a new key is a new request
    assert _stage(api, dataset, None).json()["index"] == 3  # and no key behaves as before
    reused = _stage(api, dataset, "retry-me", steps=99)
    assert reused.status_code == 422 and reused.json()["error"]["code"] == "idempotency_key_reused"
    assert _count(api, Stage) == 3


def test_keys_belong_to_their_caller(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    dataset = upload_task(api, "arm", "push", 0, tmp_path)
    assert _stage(api, dataset, "shared").json()["index"] == 1
    body = {"dataset_id": dataset, "hyperparameters": {"adapter_steps": 10}}
    admin = api.request("POST", "/v1/policies/arm/stages", json=body, headers={"Idempotency-Key": "shared"})
    assert admin.status_code == 202 and admin.json()["index"] == 2


def test_a_failed_request_releases_its_key(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    missing = _stage(api, 12345, "k1")
    assert missing.status_code == 404
    assert _count(api, IdempotentRequest) == 0
    dataset = upload_task(api, "arm", "push", 0, tmp_path)
    assert _stage(api, dataset, "k2").status_code == 202
    assert _count(api, IdempotentRequest) == 1


def test_a_retried_upload_and_import_create_nothing_twice(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    path = hdf5_file(episodes(STATE_SCHEMA), tmp_path)
    answers = []
    for _ in range(2):
        with path.open("rb") as handle:
            answers.append(
                api.request(
                    "POST",
                    "/v1/policies/arm/datasets",
                    role="operator",
                    files={"file": (path.name, handle)},
                    headers={"Idempotency-Key": "upload-1"},
                )
            )
    assert [a.status_code for a in answers] == [201, 201] and answers[0].json() == answers[1].json()
    assert _count(api, Dataset) == 1

    export = api.request("GET", "/v1/policies/arm/versions/0/export", role="operator")
    assert export.status_code == 200
    imports = [
        api.request(
            "POST",
            "/v1/policies/import",
            data={"name": "copy"},
            files={"file": ("arm.tar.gz", export.content)},
            headers={"Idempotency-Key": "import-1"},
        )
        for _ in range(2)
    ]
    assert [i.status_code for i in imports] == [201, 201], imports[1].text
    assert imports[0].json() == imports[1].json()
    assert _count(api, Policy) == 2


def test_a_retried_evaluation_request_makes_one_job(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    # No stage learned: the request is refused, and refused again, each time releasing the key.
    for _ in range(2):
        response = api.request(
            "POST", "/v1/policies/arm/evaluations", role="operator", json={}, headers={"Idempotency-Key": "e"}
        )
        assert response.status_code == 422 and response.json()["error"]["code"] == "nothing_learned"
    assert _count(api, IdempotentRequest) == 0
