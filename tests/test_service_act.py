"""The act endpoint: valid chunks with timing for a base-only policy, JSON and msgpack, images in
every accepted form, each bad observation with its own code, and model swaps that never serve half
a version."""

from __future__ import annotations

import base64
import io
import logging
import threading

import numpy as np
import pytest
from PIL import Image

from clare.data import FeatureSchema
from clare_client import msgpack_numpy
from service.core.errors import ApiError
from service.schemas.act import ActResponse
from service.serving.pool import ModelHolder
from tests.test_service_support import (
    CAMERA_SCHEMA,
    STATE_SCHEMA,
    TINY,
    Api,
    any_db_api_fixture,  # noqa: F401  (fixture)
    api_fixture,  # noqa: F401  (fixture)
)

STATE = [0.1, -0.2, 0.3, 0.0]


def _act(api: Api, body: dict, policy: str = "arm", role: str = "robot"):  # type: ignore[no-untyped-def]
    return api.request("POST", f"/v1/policies/{policy}/act", role=role, json=body)


def _act_msgpack(api: Api, body: dict, policy: str = "arm"):  # type: ignore[no-untyped-def]
    return api.request(
        "POST",
        f"/v1/policies/{policy}/act",
        role="robot",
        content=msgpack_numpy.packb(body),
        headers={"Content-Type": "application/msgpack"},
    )


def _code(response) -> str:  # type: ignore[no-untyped-def]
    assert 400 <= response.status_code < 500, response.text
    return response.json()["error"]["code"]


def test_act_on_a_base_only_policy_returns_a_chunk_with_timing(any_db_api: Api) -> None:
    api = any_db_api
    api.create_policy("arm", STATE_SCHEMA)
    response = _act(api, {"observation": {"observation.state": STATE}, "task": "push", "seed": 3})
    assert response.status_code == 200, response.text
    body = response.json()
    actions = np.asarray(body["actions"])
    assert actions.shape == (16, STATE_SCHEMA.action_dim) and np.isfinite(actions).all()
    assert body["model_version"] == 0 and body["policy"] == "arm"
    assert body["novelty"] is None
    assert body["routing"] and all(layer["adapter"] is None for layer in body["routing"].values())
    timing = body["timing"]
    assert 0 < timing["decode_ms"] <= timing["total_ms"] and 0 < timing["inference_ms"] <= timing["total_ms"]
    assert list(body) == list(ActResponse.model_fields)  # the declared model is what is returned
    assert ActResponse.model_validate(body).model_dump() == body

    again = _act(api, {"observation": {"observation.state": STATE}, "task": "push", "seed": 3}).json()
    assert again["actions"] == body["actions"]
    other = _act(api, {"observation": {"observation.state": STATE}, "task": "push", "seed": 4}).json()
    assert other["actions"] != body["actions"]


def test_msgpack_gives_the_same_chunk_as_json(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    as_json = _act(api, {"observation": {"observation.state": STATE}, "task": "push", "seed": 1}).json()
    response = _act_msgpack(
        api, {"observation": {"observation.state": np.asarray(STATE, np.float32)}, "task": "push", "seed": 1}
    )
    assert response.status_code == 200 and response.headers["content-type"] == "application/msgpack"
    body = msgpack_numpy.unpackb(response.content)
    assert body["actions"].dtype == np.float32 and body["actions"].shape == (16, 2)
    np.testing.assert_array_equal(body["actions"], np.asarray(as_json["actions"], np.float32))
    assert body["timing"]["total_ms"] > 0
    assert list(body) == list(as_json) and list(body["timing"]) == list(as_json["timing"])


def _png(image: np.ndarray, fmt: str = "PNG") -> str:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format=fmt)
    return base64.b64encode(buffer.getvalue()).decode()


def test_images_as_png_jpeg_lists_and_arrays(api: Api) -> None:
    api.create_policy("cam", CAMERA_SCHEMA)
    image = np.random.default_rng(0).integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    key = "observation.images.front"

    def chunk(value, msgpack: bool = False):  # type: ignore[no-untyped-def]
        body = {"observation": {"observation.state": STATE, key: value}, "task": "look", "seed": 0}
        if msgpack:
            body["observation"]["observation.state"] = np.asarray(STATE, np.float32)
            response = _act_msgpack(api, body, policy="cam")
            assert response.status_code == 200, response.content
            return msgpack_numpy.unpackb(response.content)["actions"]
        response = _act(api, body, policy="cam")
        assert response.status_code == 200, response.text
        return np.asarray(response.json()["actions"], np.float32)

    from_png = chunk(_png(image))
    np.testing.assert_array_equal(chunk(image.tolist()), from_png)  # PNG is lossless
    np.testing.assert_array_equal(chunk(image, msgpack=True), from_png)
    assert chunk(_png(image, "JPEG")).shape == (16, 2)


def _bad_cases() -> list[tuple[str, dict, str]]:
    good_image = _png(np.zeros((8, 8, 3), np.uint8))
    key = "observation.images.front"

    def body(**observation: object) -> dict:
        return {"observation": {"observation.state": STATE, key: good_image, **observation}, "task": "t"}

    return [
        ("short state", body(**{"observation.state": [0.1, 0.2]}), "bad_shape"),
        ("nested state", body(**{"observation.state": [STATE]}), "bad_shape"),
        ("text in state", body(**{"observation.state": [0.1, "a", 0.2, 0.3]}), "bad_dtype"),
        ("bool in state", body(**{"observation.state": [True, 0.1, 0.2, 0.3]}), "bad_dtype"),
        ("missing state", {"observation": {key: good_image}, "task": "t"}, "missing_feature"),
        ("missing camera", {"observation": {"observation.state": STATE}, "task": "t"}, "missing_feature"),
        (
            "unknown feature, strict",
            {**body(**{"observation.images.back": good_image}), "strict": True},
            "unknown_feature",
        ),
        ("invalid base64", body(**{key: "not base64!!"}), "bad_image"),
        ("not an image", body(**{key: base64.b64encode(b"hello world").decode()}), "bad_image"),
        ("wrong image size", body(**{key: _png(np.zeros((4, 8, 3), np.uint8))}), "bad_shape"),
        ("image list out of range", body(**{key: np.full((8, 8, 3), 300).tolist()}), "bad_dtype"),
        ("image list wrong shape", body(**{key: np.zeros((8, 8), int).tolist()}), "bad_shape"),
        ("image number", body(**{key: 5}), "bad_image"),
        ("no task", {"observation": {"observation.state": STATE, key: good_image}}, "validation_error"),
        ("negative seed", {**body(), "seed": -1}, "validation_error"),
        ("observation not a map", {"observation": [1, 2], "task": "t"}, "validation_error"),
    ]


@pytest.mark.parametrize(("case", "body", "code"), _bad_cases(), ids=[c[0] for c in _bad_cases()])
def test_bad_json_observations_get_their_code(api: Api, case: str, body: dict, code: str) -> None:
    api.create_policy("arm", CAMERA_SCHEMA)
    response = _act(api, body)
    assert response.status_code == 422
    assert _code(response) == code, response.json()


def test_features_the_policy_does_not_use_are_ignored_and_listed(api: Api) -> None:
    """As an upload lists a camera the policy does not use in ignored_features, act leaves it out too
    (issue 25), so one robot can send one observation to several policies; strict refuses it."""
    api.create_policy("arm", STATE_SCHEMA)
    extra = {
        "observation.state": STATE,
        "observation.images.wrist": [[[0, 0, 0]]],
        "observation.velocity": [1.0],
    }
    response = _act(api, {"observation": extra, "task": "t", "seed": 3})
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["ignored_features"] == ["observation.images.wrist", "observation.velocity"]
    plain = _act(api, {"observation": {"observation.state": STATE}, "task": "t", "seed": 3}).json()
    assert plain["ignored_features"] == [] and plain["actions"] == answer["actions"]
    strict = _act(api, {"observation": extra, "task": "t", "strict": True})
    assert strict.status_code == 422 and _code(strict) == "unknown_feature"


def test_the_answer_says_whether_the_observation_is_novel_against_the_threshold(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    answer = _act(api, {"observation": {"observation.state": STATE}, "task": "t"}).json()
    assert answer["novelty"] is None and answer["novel"] is None  # a base model has no stages
    assert answer["novelty_threshold"] == 0.5


def test_a_missing_state_key_says_how_the_keys_add_up(api: Api) -> None:
    schema = FeatureSchema(
        state_dim=6, action_dim=2, state_keys=(("observation.state", 4), ("observation.environment_state", 2))
    )
    api.create_policy("split", schema)
    response = _act(api, {"observation": {"observation.state": STATE}, "task": "t"}, policy="split")
    assert _code(response) == "missing_feature"
    message = response.json()["error"]["message"]
    assert "observation.state (4) + observation.environment_state (2) = 6 values" in message


def test_non_finite_values_are_rejected(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    raw = b'{"observation": {"observation.state": [0.1, NaN, 0.2, 0.3]}, "task": "t"}'
    response = api.request(
        "POST",
        "/v1/policies/arm/act",
        role="robot",
        content=raw,
        headers={"Content-Type": "application/json"},
    )
    assert _code(response) == "non_finite"
    state = np.asarray([0.1, np.inf, 0.2, 0.3], np.float32)
    assert (
        _code(_act_msgpack(api, {"observation": {"observation.state": state}, "task": "t"})) == "non_finite"
    )


def test_bad_msgpack_bodies(api: Api) -> None:
    api.create_policy("arm", CAMERA_SCHEMA)
    image = np.zeros((8, 8, 3), np.uint8)
    ok_state = np.asarray(STATE, np.float32)
    key = "observation.images.front"
    int_state = {"observation": {"observation.state": np.arange(4, dtype=np.int32), key: image}, "task": "t"}
    assert _code(_act_msgpack(api, int_state)) == "bad_dtype"
    float_image = {"observation": {"observation.state": ok_state, key: image.astype(np.float32)}, "task": "t"}
    assert _code(_act_msgpack(api, float_image)) == "bad_dtype"
    garbage_png = {"observation": {"observation.state": ok_state, key: b"\x89PNG garbage"}, "task": "t"}
    assert _code(_act_msgpack(api, garbage_png)) == "bad_image"
    response = api.request(
        "POST",
        "/v1/policies/arm/act",
        role="robot",
        content=b"\xc1\xc1\xc1",
        headers={"Content-Type": "application/msgpack"},
    )
    assert _code(response) == "malformed_body"


def test_body_media_type_size_policy_and_version_errors(settings) -> None:  # type: ignore[no-untyped-def]
    from tests.test_service_support import make_api

    for api in make_api(settings.model_copy(update={"max_request_bytes": 2048})):
        api.create_policy("arm", STATE_SCHEMA)
        body = {"observation": {"observation.state": STATE}, "task": "t"}
        response = api.request(
            "POST", "/v1/policies/arm/act", role="robot", content=b"x", headers={"Content-Type": "text/plain"}
        )
        assert response.status_code == 415 and _code(response) == "unsupported_media_type"
        response = api.request(
            "POST",
            "/v1/policies/arm/act",
            role="robot",
            content=b"{oops",
            headers={"Content-Type": "application/json"},
        )
        assert _code(response) == "malformed_body"
        assert _act(api, {**body, "task": "x" * 5000}).status_code == 413
        assert _code(_act(api, {**body, "task": "x" * 5000})) == "body_too_large"
        unknown = _act(api, body, policy="nope")
        assert unknown.status_code == 404 and _code(unknown) == "unknown_policy"
        pinned = _act(api, {**body, "version": 3})
        assert pinned.status_code == 404 and _code(pinned) == "unknown_version"
        assert _act(api, {**body, "version": 0}).status_code == 200


def test_act_metrics_record_latency_and_served_version(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    assert _act(api, {"observation": {"observation.state": STATE}, "task": "t"}).status_code == 200
    metrics = api.request("GET", "/metrics", role="viewer").text
    assert 'clare_act_duration_seconds_count{encoding="json",policy="arm"} 1.0' in metrics
    assert 'clare_model_version_served{policy="arm"} 0.0' in metrics
    assert 'route="/v1/policies/{policy}/act"' in metrics


# ---------------------------------------------------------------- model holder: load fully, then swap
def test_holder_swaps_only_after_a_complete_load_and_keeps_the_old_on_failure(
    caplog: pytest.LogCaptureFixture,
) -> None:
    loading = threading.Event()
    release = threading.Event()
    calls: list[int] = []

    def loader(policy_id: int, version: int) -> object:
        calls.append(version)
        if version == 1:
            loading.set()
            release.wait(5)
        if version == 2:
            raise OSError("stage 2 artifacts are corrupt")
        return f"model-v{version}"

    holder = ModelHolder(policy_id=7, loader=loader)
    assert holder.ensure_current(0).model == "model-v0"  # nothing loaded yet: the caller waits

    # While version 1 loads in the background, requests are answered by version 0 without waiting.
    assert holder.ensure_current(1).model == "model-v0"
    assert loading.wait(5)
    assert holder.ensure_current(1).model == "model-v0"
    assert holder.current is not None and holder.current.version == 0
    release.set()
    holder.wait(5)
    assert holder.current.version == 1 and holder.ensure_current(1).model == "model-v1"
    assert calls == [0, 1]  # the second request during the load did not start another

    with caplog.at_level(logging.ERROR, logger="clare.service.serving"):
        assert holder.ensure_current(2).model == "model-v1"
        holder.wait(5)
    assert holder.current.version == 1
    assert "stage 2 artifacts are corrupt" in caplog.text and "still serving version 1" in caplog.text
    assert holder.last_error is not None
    holder.ensure_current(2)
    holder.wait(5)
    assert calls.count(2) == 1  # a broken version is not retried on every request

    pinned = holder.pinned(0)
    assert pinned.version == 0 and holder.current.version == 1


def test_a_pinned_newest_version_is_answered_by_exactly_that_version() -> None:
    def loader(policy_id: int, version: int) -> object:
        if version == 3:
            raise OSError("stage 3 artifacts are corrupt")
        return f"model-v{version}"

    holder = ModelHolder(policy_id=7, loader=loader)
    assert holder.ensure_current(1).model == "model-v1"
    required = holder.require(2)
    assert required.version == 2 and required.model == "model-v2"
    assert holder.current is required  # swapped in, not loaded a second time on the side
    with pytest.raises(ApiError) as error:
        holder.require(3)
    assert error.value.status == 503 and "stage 3 artifacts are corrupt" in error.value.message
    assert holder.current.version == 2  # the failed load kept the old version serving


def test_the_current_version_only_moves_forward() -> None:
    loads: list[int] = []

    def loader(policy_id: int, version: int) -> object:
        loads.append(version)
        return f"model-v{version}"

    holder = ModelHolder(policy_id=7, loader=loader)
    assert holder.advance(2) and holder.current.version == 2 and loads == [2]
    assert holder.advance(1) and holder.advance(2) and loads == [2]  # served already: no load
    # a request that read version 1 before version 2 was swapped in is answered by version 2 ...
    assert holder.ensure_current(1).version == 2
    # ... and one pinned to version 1 gets it beside the current one, which stays version 2
    assert holder.require(1).version == 1 and holder.current.version == 2
    holder.wait(5)
    assert holder.current.version == 2 and loads == [2, 1]


def test_holder_without_any_model_reports_unavailable() -> None:
    def loader(policy_id: int, version: int) -> object:
        raise RuntimeError("disk full")

    holder = ModelHolder(policy_id=1, loader=loader)
    for _ in range(2):
        with pytest.raises(ApiError) as error:
            holder.ensure_current(0)
        assert error.value.status == 503 and error.value.code == "model_unavailable"
        assert "disk full" in error.value.message


def test_a_broken_base_checkpoint_is_a_503_not_a_crash(settings) -> None:  # type: ignore[no-untyped-def]
    from tests.test_service_support import make_api

    # no preloading: the refresher might otherwise load the base before the test deletes it
    for api in make_api(settings.model_copy(update={"serving_preload": 0})):
        policy = api.create_policy("arm", STATE_SCHEMA, overrides=TINY)
        api.store.delete(policy["base_artifact"])
        response = _act(api, {"observation": {"observation.state": STATE}, "task": "t"})
        assert response.status_code == 503 and response.json()["error"]["code"] == "model_unavailable"


# ---------------------------------------------------------------- versions published by the worker
def _publish_stage(api: Api, policy: dict, tmp_path, index: int, artifact_key: str) -> None:  # type: ignore[no-untyped-def]
    """What the worker does when a stage is complete: artifacts first, then one transaction."""
    from sqlalchemy import select

    from service.registry.models import Dataset, Policy, Stage
    from service.registry.session import session_scope

    with session_scope(api.settings.database_url) as session:
        dataset = session.scalars(select(Dataset)).first()
        session.add(
            Stage(
                policy_id=policy["id"],
                index=index,
                status="ready",
                dataset_id=dataset.id,
                progress={},
                timings={},
                artifact_key=artifact_key,
            )
        )
        session.get(Policy, policy["id"]).current_version = index


def test_a_new_ready_version_is_swapped_in_and_a_broken_one_is_not(settings, tmp_path, caplog) -> None:  # type: ignore[no-untyped-def]
    from clare.continual import ClareConfig, load_version, run_stage, save_stage
    from service.store import materialize, put_directory
    from tests.test_service_support import episodes, hdf5_file, make_api
    from tests.test_worker_support import wait_for

    for api in make_api(settings.model_copy(update={"serving_refresh_s": 0.0})):
        policy = api.create_policy("arm", STATE_SCHEMA, clare_overrides={"adapter_width": 8})
        demos = episodes(STATE_SCHEMA, count=2, length=20, task="push")
        assert api.upload("arm", hdf5_file(demos, tmp_path)).status_code == 201
        body = {"observation": {"observation.state": STATE}, "task": "push", "seed": 5}
        before = _act(api, body).json()
        assert before["model_version"] == 0

        model = load_version(materialize(api.store, policy["base_artifact"], tmp_path / "cache"), [])
        config = ClareConfig.from_dict(
            {**policy["policy_config"]["clare"], "adapter_steps": 2, "discriminator_steps": 2}
        )
        run_stage(model, demos, config)
        key = put_directory(api.store, save_stage(model, 1, tmp_path / "stage1"))
        _publish_stage(api, policy, tmp_path, 1, key)

        # the refresher loads version 1 and swaps it in, without an act asking for it
        holder = api.app.state.services.pool.holder(policy["id"])
        wait_for(lambda h=holder: h.current.version == 1, 30, "the refresher to swap version 1 in")
        after = _act(api, body).json()
        assert after["model_version"] == 1
        assert any(layer["adapter"] == 0 for layer in after["routing"].values()), after["routing"]
        assert isinstance(after["novelty"], float)
        pinned = _act(api, {**body, "version": 0}).json()
        assert pinned["model_version"] == 0 and pinned["actions"] == before["actions"]

        broken = api.store.put_bytes(b'{"format": "clare.directory/1", "files": {}}')
        _publish_stage(api, policy, tmp_path, 2, broken)
        with caplog.at_level(logging.ERROR, logger="clare.service.serving"):
            wait_for(lambda h=holder: h.last_error is not None, 30, "the refresher to try version 2")
            still = _act(api, body)
        assert still.status_code == 200 and still.json()["model_version"] == 1
        assert still.json()["actions"] == after["actions"]
        assert "loading version 2 failed" in caplog.text
        assert "version 2" in _code_message(api.request("GET", "/readyz", role="viewer"))


def _code_message(response) -> str:  # type: ignore[no-untyped-def]
    assert response.status_code == 503
    return response.json()["error"]["message"]
