"""openpi's robot protocol: the msgpack-numpy encoding of openpi's client, the mapping of its keys onto
a policy's features, and the websocket at /v1/policies/{policy}/openpi answering like the act POST.

The frames here are packed the way ``openpi_client.msgpack_numpy`` packs them (byte-string keys in
array maps), written out in ``_openpi_pack`` so a change in our decoder cannot hide in a shared
helper; tests/test_openpi_client.py drives the real package from PyPI."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from clare.data import FeatureSchema
from clare_client import msgpack_numpy
from service.core.errors import ApiError
from service.registry.models import AuditEntry
from service.registry.session import session_scope
from service.serving import openpi, openpi_codec
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

STATE = np.asarray([0.1, -0.2, 0.3, 0.0], np.float32)
PATH = "/v1/policies/arm/openpi"
SPLIT = FeatureSchema(
    state_dim=6, action_dim=2, state_keys=(("observation.state", 4), ("observation.environment_state", 2))
)


def _openpi_pack(obj: object) -> bytes:
    def array(value: object) -> object:
        if isinstance(value, np.ndarray):
            return {
                b"__ndarray__": True,
                b"data": value.tobytes(),
                b"dtype": value.dtype.str,
                b"shape": value.shape,
            }
        if isinstance(value, np.generic):
            return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.str}
        return value

    return msgpack.packb(obj, default=array)


def _openpi_unpack(frame: bytes) -> object:
    def array(obj: dict) -> object:
        if b"__ndarray__" in obj:
            return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
        if b"__npgeneric__" in obj:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        return obj

    return msgpack.unpackb(frame, object_hook=array)


def _api_key(api: Api, role: str = "robot") -> dict[str, str]:
    return {"Authorization": f"Api-Key {api.keys[role]}"}


def test_the_codec_reads_what_openpi_writes_and_writes_what_it_reads() -> None:
    frame = _openpi_pack({"observation/state": STATE, "x": np.float32(2.5), "prompt": "push"})
    got = openpi_codec.unpack(frame)
    np.testing.assert_array_equal(got["observation/state"], STATE)
    assert got["observation/state"].dtype == np.float32 and got["x"] == np.float32(2.5)
    back = _openpi_unpack(openpi_codec.pack({"actions": np.ones((16, 4), np.float32), "v": 3}))
    assert back["actions"].shape == (16, 4) and back["actions"].dtype == np.float32 and back["v"] == 3


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "not numeric"),
        ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": [2]}, "other bytes"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [1] * 9 + [0]}, "at most 8"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "sizes >= 0"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "no such", b"shape": [0]}, "unknown dtype"),
        ({b"__npgeneric__": True, b"data": b"x", b"dtype": "<f4"}, "must be a number"),
    ],
)
def test_the_codec_refuses_what_a_frame_cannot_honestly_declare(bad: dict, message: str) -> None:
    with pytest.raises(openpi_codec.OpenpiFrameError, match=message):
        openpi_codec.unpack(msgpack.packb({"observation/state": bad}))
    with pytest.raises(openpi_codec.OpenpiFrameError, match="not msgpack"):
        openpi_codec.unpack(b"\xc1 no")


def test_the_default_mapping_and_a_stored_one_on_top() -> None:
    cameras = FeatureSchema(state_dim=4, action_dim=2, cameras={"front": (8, 8)})
    default = openpi.default_mapping(cameras)
    assert default.features == {
        "observation/state": "observation.state",
        "observation/front": "observation.images.front",
        "observation/images/front": "observation.images.front",
    }
    split = openpi.default_mapping(SPLIT).features
    assert split["observation/environment_state"] == "observation.environment_state"
    stored = {"features": {"observation/exterior_image_1_left": "observation.images.front"}, "prompt": "text"}
    mapping = openpi.mapping_for(cameras, stored)
    assert (
        mapping.prompt == "text"
        and mapping.features["observation/exterior_image_1_left"] == "observation.images.front"
    )
    assert mapping.features["observation/state"] == "observation.state"  # the defaults stay
    with pytest.raises(ApiError, match="does not take"):
        openpi.check_mapping({"features": {"observation/x": "observation.images.back"}}, cameras)
    with pytest.raises(ApiError, match="reserved"):
        openpi.check_mapping({"features": {"seed": "observation.state"}}, cameras)


def test_a_frame_maps_onto_the_features_and_what_is_not_used_is_listed() -> None:
    mapping = openpi.default_mapping(SPLIT)
    raw = {
        "observation/state": STATE,
        "observation/environment_state": np.asarray([1.0, 2.0], np.float32),
        "observation/wrist_image": np.zeros((4, 4, 3), np.uint8),
        "prompt": "push",
        "seed": 7,
    }
    observation = openpi.observation(raw, SPLIT, mapping, version=None)
    np.testing.assert_array_equal(observation.state, np.asarray([0.1, -0.2, 0.3, 0.0, 1.0, 2.0], np.float32))
    assert observation.task == "push" and observation.seed == 7
    assert observation.ignored == ["observation/wrist_image"]
    with pytest.raises(ApiError, match="'prompt' must hold the instruction"):
        openpi.observation({"observation/state": STATE}, SPLIT, mapping, None)
    with pytest.raises(ApiError, match=r"state is observation.state \(4\) \+ observation.environment_state"):
        openpi.observation({"observation/state": STATE, "prompt": "p"}, SPLIT, mapping, None)


def test_an_openpi_client_connects_and_is_answered_like_the_act_post(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    with api.client.websocket_connect(PATH, headers=_api_key(api)) as socket:
        metadata = _openpi_unpack(socket.receive_bytes())
        assert metadata["policy"] == "arm" and metadata["model_version"] == 0
        assert metadata["feature_schema"] == STATE_SCHEMA.to_dict() and metadata["action_horizon"] == 16
        assert metadata["key_mapping"]["features"] == {"observation/state": "observation.state"}
        for seed in (1, 2):
            socket.send_bytes(_openpi_pack({"observation/state": STATE, "prompt": "push", "seed": seed}))
            reply = _openpi_unpack(socket.receive_bytes())
            post = api.request(
                "POST",
                "/v1/policies/arm/act",
                role="robot",
                content=msgpack_numpy.packb(
                    {"observation": {"observation.state": STATE}, "task": "push", "seed": seed}
                ),
                headers={"Content-Type": "application/msgpack"},
            )
            expected = msgpack_numpy.unpackb(post.content)
            np.testing.assert_array_equal(reply["actions"], expected["actions"])
            assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (16, 2)
            assert reply["model_version"] == 0 and reply["routing"] == expected["routing"]
            assert reply["novel"] is None and reply["novelty_threshold"] == 0.5
            assert reply["timing"]["total_ms"] > 0 and reply["ignored_features"] == []

        # an image the policy does not use is left out and named
        socket.send_bytes(
            _openpi_pack(
                {
                    "observation/state": STATE,
                    "observation/image": np.zeros((2, 2, 3), np.uint8),
                    "prompt": "p",
                }
            )
        )
        assert _openpi_unpack(socket.receive_bytes())["ignored_features"] == ["observation/image"]
        # a malformed observation is a string frame, as openpi's client expects an error; the link stays
        socket.send_bytes(_openpi_pack({"observation/state": STATE[:2], "prompt": "push"}))
        error = socket.receive_text()
        assert error.startswith("bad_shape: observation.state has shape (2,)")
        socket.send_bytes(b"\xc1 not msgpack")
        assert socket.receive_text().startswith("malformed_body:")
        socket.send_text("{}")
        assert socket.receive_text().startswith("malformed_body: send observations as binary")
        socket.send_bytes(_openpi_pack({"observation/state": STATE, "prompt": "push"}))
        assert _openpi_unpack(socket.receive_bytes())["actions"].shape == (16, 2)

    metrics = api.request("GET", "/metrics", role="viewer").text
    assert 'clare_act_duration_seconds_count{encoding="openpi",policy="arm"}' in metrics


def test_keys_and_policies_are_checked_before_the_upgrade_and_versions_pin(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    for headers in ({}, {"Authorization": "Api-Key nope"}, _api_key(api, "viewer")):
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            api.client.websocket_connect(PATH, headers=headers),
        ):
            pass
        assert refused.value.code == 1008
    unknown = "/v1/policies/nope/openpi"
    with pytest.raises(WebSocketDisconnect), api.client.websocket_connect(unknown, headers=_api_key(api)):
        pass
    bearer = {"Authorization": f"Bearer {api.keys['robot']}"}  # the native clients' scheme works too
    with api.client.websocket_connect(f"{PATH}?version=0", headers=bearer) as socket:
        socket.receive_bytes()
        socket.send_bytes(_openpi_pack({"observation/state": STATE, "prompt": "push"}))
        assert _openpi_unpack(socket.receive_bytes())["model_version"] == 0
    with api.client.websocket_connect(f"{PATH}?version=4", headers=_api_key(api)) as socket:
        socket.receive_bytes()
        socket.send_bytes(_openpi_pack({"observation/state": STATE, "prompt": "push"}))
        assert socket.receive_text().startswith("unknown_version:")


def test_a_mapping_stored_with_the_policy_covers_another_layout(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    path = "/v1/policies/arm/openpi/mapping"
    assert api.request("GET", path, role="viewer").json()["stored"] is None
    body = {"features": {"observation/joint_position": "observation.state"}, "prompt": "instruction"}
    assert api.request("PUT", path, role="robot", json=body).status_code == 403
    bad = api.request("PUT", path, role="operator", json={"features": {"x": "observation.images.cam"}})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "unknown_feature"
    stored = api.request("PUT", path, role="operator", json=body)
    assert stored.status_code == 200, stored.text
    assert stored.json()["features"]["observation/joint_position"] == "observation.state"
    assert stored.json()["stored"] == body
    with api.client.websocket_connect(PATH, headers=_api_key(api)) as socket:
        assert _openpi_unpack(socket.receive_bytes())["key_mapping"]["prompt"] == "instruction"
        socket.send_bytes(
            _openpi_pack({"observation/joint_position": STATE, "instruction": "push", "seed": 1})
        )
        reply = _openpi_unpack(socket.receive_bytes())
        assert reply["actions"].shape == (16, 2) and reply["ignored_features"] == []
    reset = api.request("DELETE", path, role="operator")
    assert reset.status_code == 200 and reset.json()["stored"] is None
    with session_scope(api.settings.database_url) as session:
        actions = [(e.action, e.actor) for e in session.scalars(select(AuditEntry).order_by(AuditEntry.id))]
    assert actions[-2:] == [("policy.openpi_mapping", "test-operator")] * 2
