"""The HTTP API on SQLite (and PostgreSQL where marked): policies, dataset uploads, stages, the
read-only lists the worker fills, keys, the audit trail, errors, health, metrics and OpenAPI."""

from __future__ import annotations

import gzip
import io
import tarfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, event, inspect, select
from sqlalchemy.exc import InvalidRequestError

from clare.data import FeatureSchema, load_dataset
from service.registry import stages as stage_registry
from service.registry.models import (
    Adapter,
    AuditEntry,
    Dataset,
    Discriminator,
    Evaluation,
    Policy,
    Stage,
)
from service.registry.session import session_scope
from service.store import materialize
from tests.test_service_support import (
    CAMERA_SCHEMA,
    STATE_SCHEMA,
    TINY,
    Api,
    any_db_api_fixture,  # noqa: F401  (fixture)
    api_fixture,  # noqa: F401  (fixture)
    episodes,
    hdf5_file,
    lerobot_archive,
    make_api,
    stored_files,
    tar_with,
)
from tests.test_store import _s3_client, moto_endpoint  # noqa: F401  (fixture)


def _error(response, status: int, code: str) -> str:  # type: ignore[no-untyped-def]
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] == code, body
    assert body["error"]["message"]
    return body["error"]["message"]


# ---------------------------------------------------------------- policies
def test_policy_create_list_get(any_db_api: Api) -> None:
    api = any_db_api
    created = api.create_policy("arm-1", CAMERA_SCHEMA, description="bench arm")
    assert created["name"] == "arm-1" and created["current_version"] == 0
    assert created["feature_schema"] == CAMERA_SCHEMA.to_dict()
    assert created["policy_config"]["policy"]["dim"] == 32
    base = materialize(api.store, created["base_artifact"], api.settings.data_dir / "check")
    assert (base / "model.safetensors").is_file() and (base / "clare.json").is_file()

    listed = api.request("GET", "/v1/policies", role="viewer").json()
    assert [p["name"] for p in listed] == ["arm-1"]
    got = api.request("GET", "/v1/policies/arm-1", role="viewer").json()
    assert got == created

    _error(api.request("POST", "/v1/policies", json={**_policy_body("arm-1")}), 409, "policy_exists")
    _error(api.request("GET", "/v1/policies/nope", role="viewer"), 404, "unknown_policy")


def _policy_body(name: str, **extra: object) -> dict[str, object]:
    return {"name": name, "feature_schema": STATE_SCHEMA.to_dict(), "preset": "tiny", **extra}


def test_policy_create_rejects_bad_configs(api: Api) -> None:
    message = _error(
        api.request("POST", "/v1/policies", json=_policy_body("a", overrides={"no_such_field": 1})),
        422,
        "invalid_policy_config",
    )
    assert "no_such_field" in message
    _error(api.request("POST", "/v1/policies", json=_policy_body("Bad Name!")), 422, "validation_error")
    body = _policy_body("b")
    body["feature_schema"] = {"state_dim": 0, "action_dim": 2}
    _error(api.request("POST", "/v1/policies", json=body), 422, "validation_error")
    with session_scope(api.settings.database_url) as session:
        assert session.scalars(select(Policy)).all() == []


# ---------------------------------------------------------------- datasets
def test_lerobot_upload_round_trip_and_duplicates(any_db_api: Api, tmp_path: Path) -> None:
    api = any_db_api
    api.create_policy("arm", CAMERA_SCHEMA)
    original = episodes(CAMERA_SCHEMA, count=3, length=5, task="open the drawer")
    archive = lerobot_archive(original, tmp_path)

    response = api.upload("arm", archive)
    assert response.status_code == 201, response.text
    record = response.json()
    assert record["format"] == "lerobot" and "status" not in record and not record["duplicate"]
    assert (record["num_episodes"], record["num_frames"], record["tasks"]) == (3, 15, ["open the drawer"])
    assert record["size_bytes"] == archive.stat().st_size

    # The stored blob is the uploaded file, and it reads back to the same episodes.
    stored = tmp_path / "stored.tar.gz"
    stored.write_bytes(api.store.get(record["artifact_key"]))
    assert stored.read_bytes() == archive.read_bytes()
    loaded = load_dataset(stored, schema=CAMERA_SCHEMA)
    for a, b in zip(original.episodes, loaded.episodes, strict=True):
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.images["front"], b.images["front"])

    again = api.upload("arm", archive, name="renamed.tar.gz")
    assert again.status_code == 200 and again.json()["duplicate"] is True
    assert again.json()["id"] == record["id"]
    listed = api.request("GET", "/v1/policies/arm/datasets", role="viewer").json()
    assert [d["id"] for d in listed] == [record["id"]]
    assert (
        api.request("GET", f"/v1/policies/arm/datasets/{record['id']}", role="viewer").json()["sha256"]
        == (record["sha256"])
    )
    _error(api.request("GET", "/v1/policies/arm/datasets/999", role="viewer"), 404, "unknown_dataset")


@pytest.mark.parametrize("kind", ["hdf5", ".zip", ".tar"])
def test_hdf5_and_other_archive_uploads_round_trip(api: Api, tmp_path: Path, kind: str) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    original = episodes(STATE_SCHEMA, count=2, length=7, task="close the window")
    path = hdf5_file(original, tmp_path) if kind == "hdf5" else lerobot_archive(original, tmp_path, kind)
    response = api.upload("arm", path)
    assert response.status_code == 201, response.text
    record = response.json()
    assert record["format"] == ("hdf5" if kind == "hdf5" else "lerobot")
    assert (record["num_episodes"], record["num_frames"]) == (2, 14)
    stored = tmp_path / f"stored{path.name}"
    stored.write_bytes(api.store.get(record["artifact_key"]))
    loaded = load_dataset(stored, schema=STATE_SCHEMA)
    np.testing.assert_array_equal(loaded.episodes[1].action, original.episodes[1].action)


def _nan_hdf5(tmp_path: Path) -> Path:
    path = hdf5_file(episodes(STATE_SCHEMA), tmp_path)
    with h5py.File(path, "r+") as handle:
        demo = handle["data"][sorted(handle["data"])[0]]
        actions = demo["actions"][...]
        actions[2, 1] = np.nan
        demo["actions"][...] = actions
    return path


def _traversal_tar(tmp_path: Path) -> Path:
    info = tarfile.TarInfo("../escape.txt")
    info.size = 4
    return tar_with(tmp_path / "evil.tar", [(info, b"evil")])


def _symlink_tar(tmp_path: Path) -> Path:
    info = tarfile.TarInfo("meta/info.json")
    info.type = tarfile.SYMTYPE
    info.linkname = "/etc/passwd"
    return tar_with(tmp_path / "link.tar", [(info, None)])


def _bomb(tmp_path: Path) -> Path:
    info = tarfile.TarInfo("data/zeros.bin")
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w") as archive:
        info.size = 40 << 20
        archive.addfile(info, io.BytesIO(bytes(info.size)))
    path = tmp_path / "bomb.tar.gz"
    path.write_bytes(gzip.compress(raw.getvalue(), compresslevel=9))
    return path


def _garbage(tmp_path: Path) -> Path:
    path = tmp_path / "garbage.tar.gz"
    path.write_bytes(b"\x1f\x8b this is not a gzip stream at all" * 10)
    return path


def _wrong_schema(tmp_path: Path) -> Path:
    return lerobot_archive(episodes(FeatureSchema(state_dim=5, action_dim=2)), tmp_path)


def _empty_zip(tmp_path: Path) -> Path:
    import zipfile

    path = tmp_path / "empty.zip"
    zipfile.ZipFile(path, "w").close()
    return path


@pytest.mark.parametrize(
    ("make", "status", "code"),
    [
        (_wrong_schema, 422, "schema_mismatch"),
        (_nan_hdf5, 422, "non_finite"),
        (_garbage, 422, "corrupt_file"),
        (_empty_zip, 422, "corrupt_file"),
        (_traversal_tar, 422, "unsafe_archive"),
        (_symlink_tar, 422, "unsafe_archive"),
        (_bomb, 413, "too_large"),
    ],
    ids=["schema", "nan", "corrupt", "empty-archive", "traversal", "symlink", "bomb"],
)
def test_bad_uploads_get_their_code_and_leave_nothing(api: Api, tmp_path: Path, make, status, code) -> None:  # type: ignore[no-untyped-def]
    api.create_policy("arm", STATE_SCHEMA)
    before = stored_files(api.settings.artifact_root)
    path = make(tmp_path)
    _error(api.upload("arm", path), status, code)
    assert stored_files(api.settings.artifact_root) == before
    assert not any((api.settings.data_dir / "tmp").iterdir())
    with session_scope(api.settings.database_url) as session:
        assert session.scalars(select(Dataset)).all() == []


def test_upload_format_and_size_limits(settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    small = settings.model_copy(update={"max_upload_bytes": 4096})
    for small_api in make_api(small):
        api = small_api
        api.create_policy("arm", STATE_SCHEMA)
        text = tmp_path / "notes.txt"
        text.write_text("hello")
        _error(api.upload("arm", text), 415, "unsupported_format")
        big = hdf5_file(episodes(STATE_SCHEMA, count=4, length=50), tmp_path)
        assert big.stat().st_size > 4096
        _error(api.upload("arm", big), 413, "body_too_large")

        # Streamed without Content-Length: stopped once the bytes cross the limit.
        def chunks():  # type: ignore[no-untyped-def]
            for _ in range(100):
                yield b"x" * 1024

        response = api.request(
            "POST",
            "/v1/policies/arm/datasets",
            role="operator",
            content=chunks(),
            headers={"Content-Type": "multipart/form-data; boundary=xyz"},
        )
        _error(response, 413, "body_too_large")
        _error(api.upload("nope", text), 404, "unknown_policy")
        with session_scope(small.database_url) as session:
            assert session.scalars(select(Dataset)).all() == []


# ---------------------------------------------------------------- stages
def _dataset(api: Api, tmp_path: Path, policy: str = "arm", seed: int = 0) -> int:
    response = api.upload(policy, hdf5_file(episodes(STATE_SCHEMA, seed=seed), tmp_path / str(seed)))
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def test_stage_create_list_get(any_db_api: Api, tmp_path: Path) -> None:
    api = any_db_api
    api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)

    response = api.request(
        "POST",
        "/v1/policies/arm/stages",
        role="operator",
        json={"dataset_id": dataset_id, "hyperparameters": {"adapter_steps": 5}},
    )
    assert response.status_code == 202, response.text
    first = response.json()
    assert (first["index"], first["status"], first["dataset_id"]) == (1, "queued", dataset_id)
    assert first["progress"]["phase"] == "queued" and first["record"] is None
    # the configuration it trains with, resolved now: the policy's, updated by the hyperparameters
    policy_clare = api.request("GET", "/v1/policies/arm", role="viewer").json()["policy_config"]["clare"]
    assert first["config"] == {**policy_clare, "adapter_steps": 5}
    second = api.request("POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id})
    assert second.status_code == 202 and second.json()["index"] == 2
    assert api.queue.drain() == [first["id"], second.json()["id"]]

    listed = api.request("GET", "/v1/policies/arm/stages", role="viewer").json()
    assert [s["index"] for s in listed] == [1, 2]
    assert api.request("GET", "/v1/policies/arm/stages/1", role="viewer").json() == first
    _error(api.request("GET", "/v1/policies/arm/stages/9", role="viewer"), 404, "unknown_stage")
    _error(
        api.request("POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": 999}),
        404,
        "unknown_dataset",
    )
    message = _error(
        api.request(
            "POST",
            "/v1/policies/arm/stages",
            role="operator",
            json={"dataset_id": dataset_id, "hyperparameters": {"gamma": "high", "adapter_steps": 3}},
        ),
        422,
        "invalid_hyperparameters",
    )
    assert "gamma" in message
    _error(
        api.request(
            "POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id, "extra": 1}
        ),
        422,
        "validation_error",
    )


def _layer(z_scores: list[float]) -> dict[str, object]:
    return {
        "name": "proj_cond",
        "z_scores": z_scores,
        "mean_errors": [0.2] * len(z_scores),
        "expanded": True,
        "reason": "all z-scores > gamma=2.5",
        "adapter": 1,
        "discriminator": len(z_scores),
        "links": list(range(len(z_scores) + 1)),
        "adapter_parameters": 100,
        "discriminator_parameters": 50,
        "discriminator_loss": 0.01,
        "error_mean": 0.1,
        "error_std": 0.02,
        "prior_statistics": [[0.1, 0.02]] * len(z_scores),
    }


WARNING = {"kind": "error_spread", "message": "proj_cond separates nothing", "layer": "proj_cond"}


def _stages_one_ready(api: Api, tmp_path: Path) -> dict[str, object]:
    """Policy arm with stage 1 ready (its record written as a worker publishes it) and stage 2 queued;
    stage 1's record."""
    api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)
    for _ in range(2):
        response = api.request(
            "POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id}
        )
        assert response.status_code == 202, response.text
    record = {
        "stage": 1,
        "tasks": ["push"],
        "num_frames": 40,
        "layers": [_layer([34.0 - j for j in range(30)])],  # the lowest z-scores are the last ones
        "adapters_added": 1,
        "warnings": [WARNING],
    }
    with session_scope(api.settings.database_url) as session:
        stage = session.scalars(select(Stage).where(Stage.index == 1)).one()
        assert stage_registry.claim(session, stage.id)
        assert stage_registry.publish(
            session, stage.id, record=record, timings={}, artifact_key="k", loss=0.3
        )
    return record


def test_the_stage_list_answers_summaries_and_records_only_when_asked(api: Api, tmp_path: Path) -> None:
    record = _stages_one_ready(api, tmp_path)
    detail = api.request("GET", "/v1/policies/arm/stages/1", role="viewer").json()
    assert detail["record"]["layers"][0]["z_scores"] == record["layers"][0]["z_scores"]  # type: ignore[index]

    listed = api.request("GET", "/v1/policies/arm/stages", role="viewer").json()
    assert [(s["index"], s["status"]) for s in listed] == [(1, "ready"), (2, "queued")]
    assert all("record" not in s for s in listed)
    ready, queued = listed
    assert {k: v for k, v in ready.items() if k != "summary"} == {
        k: v for k, v in detail.items() if k != "record"
    }
    summary = ready["summary"]
    assert summary["tasks"] == ["push"] and summary["adapters_added"] == 1
    assert summary["adapter_parameters"] == 100 and summary["discriminator_parameters"] == 50
    assert summary["warnings"] == [{**WARNING, "dimension": None, "value": None}]
    (layer,) = summary["layers"]
    assert layer["earlier"] == 30 and layer["lowest"] == [[31 - i, 4.0 + i] for i in range(1, 13)]
    assert queued["summary"] is None

    with_records = api.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").json()
    assert [s["record"] for s in with_records] == [detail["record"], None]
    assert [s["summary"] for s in with_records] == [summary, None]

    for bad in ("records", "RECORD", "summary", ""):
        response = api.request("GET", f"/v1/policies/arm/stages?include={bad}", role="viewer")
        assert "include" in _error(response, 422, "validation_error"), bad


def test_the_stage_list_does_not_read_the_record_column(api: Api, tmp_path: Path) -> None:
    _stages_one_ready(api, tmp_path)
    selected: list[str] = []

    def keep(_conn, _cursor, statement: str, *_rest: object) -> None:  # type: ignore[no-untyped-def]
        if statement.lstrip().upper().startswith("SELECT") and "FROM stages" in statement:
            selected.append(statement)

    event.listen(Engine, "before_cursor_execute", keep)
    try:
        assert api.request("GET", "/v1/policies/arm/stages", role="viewer").status_code == 200
        summaries = list(selected)
        selected.clear()
        assert api.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").status_code == 200
    finally:
        event.remove(Engine, "before_cursor_execute", keep)
    assert summaries and not any("stages.record" in statement for statement in summaries), summaries
    assert any("stages.record" in statement for statement in selected), selected

    with session_scope(api.settings.database_url) as session:
        policy_id = session.scalars(select(Policy.id).where(Policy.name == "arm")).one()
        lean = stage_registry.listed(session, policy_id, records=False)
        assert lean and all("record" in inspect(stage).unloaded for stage in lean)
        with pytest.raises(InvalidRequestError):  # touching it raises instead of loading it row by row
            _ = lean[0].record


def test_a_stage_that_cannot_be_queued_is_not_recorded(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)

    def broken(stage_id: int) -> None:
        raise ConnectionError("broker down")

    api.app.state.services.queue.send_stage = broken
    response = api.request(
        "POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id}
    )
    assert "broker down" in _error(response, 503, "queue_unavailable")
    with session_scope(api.settings.database_url) as session:
        assert session.scalars(select(Stage)).all() == []
        assert "stage.create" not in [e.action for e in session.scalars(select(AuditEntry))]


def test_datasets_of_another_policy_cannot_be_learned(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    api.create_policy("other", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path, policy="other")
    response = api.request(
        "POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id}
    )
    _error(response, 404, "unknown_dataset")


# ---------------------------------------------------------------- worker-written lists
def test_adapters_discriminators_and_evaluations_lists(any_db_api: Api, tmp_path: Path) -> None:
    api = any_db_api
    policy = api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)
    with session_scope(api.settings.database_url) as session:
        stages = [
            Stage(
                policy_id=policy["id"],
                index=n,
                status="ready",
                dataset_id=dataset_id,
                progress={},
                timings={},
            )
            for n in (1, 2)
        ]
        session.add_all(stages)
        session.flush()
        adapter = Adapter(
            policy_id=policy["id"], layer="proj_state", index=0, stage_id=stages[0].id, num_params=99
        )
        session.add(adapter)
        session.flush()
        session.add_all(
            [
                Discriminator(
                    policy_id=policy["id"],
                    layer="proj_state",
                    stage_id=stage.id,
                    running_mean=0.5 + stage.index,
                    running_std=0.1,
                    adapter_id=adapter.id,
                    auxiliary=stage.index == 2,
                )
                for stage in stages
            ]
        )
        session.add(
            Evaluation(
                policy_id=policy["id"],
                task="push",
                task_index=1,
                stage_index=2,
                success_rate=0.75,
                rollouts=8,
            )
        )

    adapters = api.request("GET", "/v1/policies/arm/adapters", role="viewer").json()
    assert adapters == [{"id": adapter.id, "layer": "proj_state", "index": 0, "stage": 1, "num_params": 99}]
    discriminators = api.request("GET", "/v1/policies/arm/discriminators", role="viewer").json()
    assert [(d["stage"], d["auxiliary"], d["adapter_index"], d["running_mean"]) for d in discriminators] == [
        (1, False, 0, 1.5),
        (2, True, 0, 2.5),
    ]
    evaluations = api.request("GET", "/v1/policies/arm/evaluations", role="viewer").json()
    assert [(e["task_index"], e["stage_index"], e["success_rate"]) for e in evaluations] == [(1, 2, 0.75)]
    for path in ("adapters", "discriminators", "evaluations"):
        _error(api.request("GET", f"/v1/policies/nope/{path}", role="viewer"), 404, "unknown_policy")


# ---------------------------------------------------------------- keys and audit
def test_keys_are_created_listed_and_revoked_through_the_api(api: Api) -> None:
    response = api.request("POST", "/v1/keys", json={"role": "viewer", "name": "dashboard"})
    assert response.status_code == 201
    created = response.json()
    secret = created["key"]
    assert created["prefix"] == secret[:12] and created["role"] == "viewer"
    listed = api.request("GET", "/v1/keys").json()
    assert all("key" not in k and "key_hash" not in k for k in listed)
    assert api.client.get("/v1/policies", headers={"Authorization": f"Bearer {secret}"}).status_code == 200
    revoked = api.request("DELETE", f"/v1/keys/{created['id']}")
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    _error(api.client.get("/v1/policies", headers={"Authorization": f"Bearer {secret}"}), 401, "invalid_key")
    _error(api.request("DELETE", "/v1/keys/999"), 404, "unknown_key")
    _error(api.request("POST", "/v1/keys", json={"role": "root"}), 422, "validation_error")


def test_changes_are_written_to_the_audit_log(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)
    api.request("POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id})
    with session_scope(api.settings.database_url) as session:
        entries = session.scalars(select(AuditEntry).order_by(AuditEntry.id)).all()
        assert [(e.action, e.actor) for e in entries] == [
            ("policy.create", "test-admin"),
            ("dataset.upload", "test-operator"),
            ("stage.create", "test-operator"),
        ]
        assert all(e.actor_key_id is not None for e in entries)
        assert entries[2].target == "arm/stages/1"


# ---------------------------------------------------------------- errors, health, docs
def test_unknown_routes_and_methods_use_the_error_shape(api: Api) -> None:
    _error(api.request("GET", "/v1/nothing"), 404, "not_found")
    _error(api.request("PUT", "/v1/policies"), 405, "method_not_allowed")
    _error(
        api.request(
            "POST", "/v1/policies", content=b"{not json", headers={"Content-Type": "application/json"}
        ),
        422,
        "validation_error",
    )


def test_health_readiness_and_metrics(api: Api) -> None:
    assert api.client.get("/healthz").json() == {"status": "ok"}
    assert api.client.get("/readyz").status_code == 200
    policy = api.create_policy("arm", STATE_SCHEMA)
    api.request("GET", "/v1/policies/arm", role="viewer")
    metrics = api.request("GET", "/metrics", role="viewer").text
    assert 'route="/v1/policies/{policy}"' in metrics
    assert "clare_stage_queue_depth 0.0" in metrics

    api.store.delete(policy["base_artifact"])
    message = _error(api.request("GET", "/readyz", role="viewer"), 503, "not_ready")  # a reader's reasons
    assert "arm" in message and "base checkpoint" in message


def test_queue_depth_counts_queued_stages(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    dataset_id = _dataset(api, tmp_path)
    for _ in range(2):
        api.request("POST", "/v1/policies/arm/stages", role="operator", json={"dataset_id": dataset_id})
    assert "clare_stage_queue_depth 2.0" in api.request("GET", "/metrics", role="viewer").text


def test_openapi_documents_every_route_with_examples(api: Api) -> None:
    spec = api.client.get("/openapi.json").json()
    paths = spec["paths"]
    for path in (
        "/v1/policies",
        "/v1/policies/{policy}",
        "/v1/policies/{policy}/datasets",
        "/v1/policies/{policy}/stages",
        "/v1/policies/{policy}/stages/{n}",
        "/v1/policies/{policy}/adapters",
        "/v1/policies/{policy}/discriminators",
        "/v1/policies/{policy}/evaluations",
        "/v1/policies/{policy}/act",
        "/v1/keys",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert path in paths, path
    act = paths["/v1/policies/{policy}/act"]["post"]["requestBody"]["content"]
    assert set(act) == {"application/json", "application/msgpack"}
    assert act["application/json"]["example"]["observation"]["observation.state"]
    schemas = spec["components"]["schemas"]
    for name in ("PolicyCreate", "PolicyOut", "StageOut", "DatasetOut", "ActResponse", "ErrorResponse"):
        assert schemas[name].get("examples"), name
    assert api.client.get("/docs").status_code == 200


# ---------------------------------------------------------------- policies from uploaded checkpoints
def _checkpoint_archive(tmp_path: Path, clare_base: bool, suffix: str = ".tar.gz") -> tuple[Path, object]:
    import torch

    from clare.continual import ClareConfig, ClarePolicy, save_base
    from clare.policy import FlowMatchingPolicy, PolicyConfig

    torch.manual_seed(1)
    policy = FlowMatchingPolicy(PolicyConfig.preset("tiny", STATE_SCHEMA, **TINY))
    directory = tmp_path / "ckpt"
    if clare_base:
        save_base(ClarePolicy(policy, ClareConfig.preset("small")), directory)
    else:
        policy.save_pretrained(directory)
    return _archive_dir(directory, tmp_path / f"ckpt{suffix}"), policy


def _archive_dir(directory: Path, path: Path) -> Path:
    import zipfile

    if path.suffix == ".zip":
        with zipfile.ZipFile(path, "w") as archive:
            for file in sorted(directory.rglob("*")):
                archive.write(file, file.relative_to(directory).as_posix())
    else:
        with tarfile.open(path, "w:gz") as archive:
            archive.add(directory, arcname="checkpoint")
    return path


def _import(api: Api, path: Path, name: str = "pretrained", **form: str):  # type: ignore[no-untyped-def]
    with path.open("rb") as handle:
        return api.request(
            "POST", "/v1/policies/import", data={"name": name, **form}, files={"file": (path.name, handle)}
        )


@pytest.mark.parametrize(("clare_base", "suffix"), [(False, ".tar.gz"), (True, ".zip")])
def test_policies_import_uploaded_checkpoints(
    api: Api, tmp_path: Path, clare_base: bool, suffix: str
) -> None:
    import torch

    path, policy = _checkpoint_archive(tmp_path, clare_base, suffix)
    response = _import(api, path, clare_overrides='{"gamma": 1.5}')
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["feature_schema"] == STATE_SCHEMA.to_dict()
    assert created["policy_config"]["clare"]["gamma"] == (
        2.5 if clare_base else 1.5
    )  # a CLARE base keeps its own

    # The served model is the uploaded one: same seed, same chunk as in-process.
    act = api.request(
        "POST",
        "/v1/policies/pretrained/act",
        role="robot",
        json={"observation": {"observation.state": [0.1, 0.2, 0.3, 0.4]}, "task": "push", "seed": 9},
    )
    assert act.status_code == 200, act.text
    expected = policy.eval().predict_action_chunk(
        {"observation.state": torch.tensor([[0.1, 0.2, 0.3, 0.4]]), "task": ["push"]}, seed=9
    )
    np.testing.assert_allclose(np.asarray(act.json()["actions"]), expected[0].numpy(), rtol=1e-5, atol=1e-6)
    _error(_import(api, path), 409, "policy_exists")


def test_bad_checkpoint_uploads_leave_nothing(api: Api, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "notes.txt").write_text("no checkpoint here")
    no_config = _archive_dir(empty, tmp_path / "none.tar.gz")
    broken_dir = tmp_path / "broken"
    broken_dir.mkdir()
    (broken_dir / "config.json").write_text('{"format_version": 1, "config": {}}')
    (broken_dir / "model.safetensors").write_bytes(b"not tensors")
    broken = _archive_dir(broken_dir, tmp_path / "broken.tar.gz")
    text = tmp_path / "ckpt.txt"
    text.write_text("hello")
    before = stored_files(api.settings.artifact_root)
    _error(_import(api, no_config), 422, "invalid_checkpoint")
    message = _error(_import(api, broken), 422, "invalid_checkpoint")
    assert str(api.settings.data_dir) not in message and "/tmp" not in message  # no server path
    no_weights = tmp_path / "no-weights"
    no_weights.mkdir()
    (no_weights / "config.json").write_text('{"format_version": 1, "config": {}}')
    message = _error(
        _import(api, _archive_dir(no_weights, tmp_path / "nw.tar.gz")), 422, "invalid_checkpoint"
    )
    assert "model.safetensors" in message and str(api.settings.data_dir) not in message
    _error(_import(api, _traversal_tar(tmp_path)), 422, "unsafe_archive")
    _error(_import(api, text), 415, "unsupported_format")
    path, _ = _checkpoint_archive(tmp_path, clare_base=False)
    _error(_import(api, path, clare_overrides="[1]"), 422, "validation_error")
    _error(_import(api, path, clare_overrides='{"no_such": 1}'), 422, "invalid_policy_config")
    _error(_import(api, path, name="Not Valid"), 422, "validation_error")
    assert stored_files(api.settings.artifact_root) == before
    assert not any((api.settings.data_dir / "tmp").iterdir())
    with session_scope(api.settings.database_url) as session:
        assert session.scalars(select(Policy)).all() == []


def test_the_service_runs_on_the_s3_store(settings, tmp_path: Path, monkeypatch, request) -> None:  # type: ignore[no-untyped-def]
    endpoint = request.getfixturevalue("moto_endpoint")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    _s3_client(endpoint).create_bucket(Bucket="clare-service")
    s3 = settings.model_copy(
        update={"artifact_backend": "s3", "s3_bucket": "clare-service", "s3_endpoint_url": endpoint}
    )
    for api in make_api(s3):
        assert type(api.store).__name__ == "S3Store"
        api.create_policy("arm", STATE_SCHEMA)
        record = api.upload("arm", hdf5_file(episodes(STATE_SCHEMA), tmp_path)).json()
        body = (
            _s3_client(endpoint).get_object(Bucket="clare-service", Key=record["artifact_key"])["Body"].read()
        )
        assert body == (tmp_path / "demos.hdf5").read_bytes()
        act = api.request(
            "POST",
            "/v1/policies/arm/act",
            role="robot",
            json={"observation": {"observation.state": [0.0] * 4}, "task": "push"},
        )
        assert act.status_code == 200, act.text
        assert api.client.get("/readyz").status_code == 200


def test_a_failure_after_storing_removes_the_blob_and_the_row(api: Api, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from service.api.routes import datasets as datasets_route

    api.create_policy("arm", STATE_SCHEMA)
    before = stored_files(api.settings.artifact_root)

    def failing_audit(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("registry went away mid-transaction")

    monkeypatch.setattr(datasets_route, "audit", failing_audit)
    path = hdf5_file(episodes(STATE_SCHEMA), tmp_path)
    with path.open("rb") as handle:
        response = TestClient(api.app, base_url="http://localhost", raise_server_exceptions=False).post(
            "/v1/policies/arm/datasets", headers=api.auth("operator"), files={"file": (path.name, handle)}
        )
    _error(response, 500, "internal_error")
    assert stored_files(api.settings.artifact_root) == before
    assert not any((api.settings.data_dir / "tmp").iterdir())
    with session_scope(api.settings.database_url) as session:
        assert session.scalars(select(Dataset)).all() == []
