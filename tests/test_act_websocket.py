"""The persistent act connection: a metadata handshake first, then msgpack (or JSON) frames answered
exactly as the POST answers them; bad frames get the error body and keep the connection, refused keys
and unknown policies close it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from starlette.websockets import WebSocketDisconnect

from clare_client import msgpack_numpy
from service.schemas.act import ActResponse, ActSocketMetadata
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

STATE = np.asarray([0.1, -0.2, 0.3, 0.0], np.float32)
PATH = "/v1/policies/arm/act/ws"


def _observation(seed: int = 0, **extra: object) -> dict:
    return {"observation": {"observation.state": STATE}, "task": "push", "seed": seed, **extra}


def test_handshake_then_frames_answered_like_the_post(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    with api.client.websocket_connect(PATH, headers=api.auth("robot")) as socket:
        metadata = ActSocketMetadata.model_validate(msgpack_numpy.unpackb(socket.receive_bytes()))
        assert metadata.policy == "arm" and metadata.model_version == 0
        assert metadata.feature_schema == STATE_SCHEMA.to_dict()
        assert metadata.chunk_size == 16
        for seed in (1, 2):
            socket.send_bytes(msgpack_numpy.packb(_observation(seed)))
            reply = msgpack_numpy.unpackb(socket.receive_bytes())
            post = api.request(
                "POST",
                "/v1/policies/arm/act",
                role="robot",
                content=msgpack_numpy.packb(_observation(seed)),
                headers={"Content-Type": "application/msgpack"},
            )
            expected = msgpack_numpy.unpackb(post.content)
            np.testing.assert_array_equal(reply["actions"], expected["actions"])
            assert reply["actions"].dtype == np.float32 and reply["model_version"] == 0
            assert list(reply) == list(ActResponse.model_fields)
            assert reply["routing"] == expected["routing"] and reply["timing"]["total_ms"] > 0

        # a text frame is the JSON form, answered in JSON
        socket.send_text(
            json.dumps({**_observation(1), "observation": {"observation.state": STATE.tolist()}})
        )
        as_json = ActResponse.model_validate(json.loads(socket.receive_text()))
        np.testing.assert_array_equal(np.asarray(as_json.actions, np.float32), reply_of(api, 1))

        # a bad observation gets the error body, and the connection goes on
        socket.send_bytes(msgpack_numpy.packb({"observation": {"observation.state": STATE[:2]}, "task": "t"}))
        error = msgpack_numpy.unpackb(socket.receive_bytes())
        assert error == {"error": {"code": "bad_shape", "message": error["error"]["message"]}}
        socket.send_bytes(b"\xc1 not msgpack")
        assert msgpack_numpy.unpackb(socket.receive_bytes())["error"]["code"] == "malformed_body"
        socket.send_bytes(msgpack_numpy.packb(_observation(3, version=5)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["error"]["code"] == "unknown_version"
        socket.send_bytes(msgpack_numpy.packb(_observation(3)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["actions"].shape == (16, 2)

    metrics = api.request("GET", "/metrics", role="viewer").text
    assert 'clare_act_duration_seconds_count{encoding="msgpack",policy="arm"}' in metrics


def reply_of(api: Api, seed: int) -> np.ndarray:
    body = {"observation": {"observation.state": STATE.tolist()}, "task": "push", "seed": seed}
    response = api.request("POST", "/v1/policies/arm/act", role="robot", json=body)
    return np.asarray(response.json()["actions"], np.float32)


@pytest.mark.parametrize(
    ("role", "path", "code"),
    [
        (None, PATH, "missing_key"),
        ("viewer", PATH, "forbidden"),
        ("robot", "/v1/policies/nope/act/ws", "unknown_policy"),
    ],
)
def test_refused_connections_get_the_error_and_close_1008(
    api: Api, role: str | None, path: str, code: str
) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    headers = api.auth(role) if role else {}
    with api.client.websocket_connect(path, headers=headers) as socket:
        assert msgpack_numpy.unpackb(socket.receive_bytes())["error"]["code"] == code
        with pytest.raises(WebSocketDisconnect) as closed:
            socket.receive_bytes()
    assert closed.value.code == 1008


def test_an_oversized_frame_is_refused_and_the_connection_goes_on(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    limit = 4096
    api.app.state.services.settings.max_request_bytes = limit
    with api.client.websocket_connect(PATH, headers=api.auth("robot")) as socket:
        socket.receive_bytes()
        socket.send_bytes(b"\x00" * (limit + 1))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["error"]["code"] == "body_too_large"
        socket.send_bytes(msgpack_numpy.packb(_observation(1)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["model_version"] == 0


def test_a_key_revoked_meanwhile_closes_the_connection(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    robot = next(k for k in api.request("GET", "/v1/keys").json() if k["role"] == "robot")
    with api.client.websocket_connect(PATH, headers=api.auth("robot")) as socket:
        socket.receive_bytes()
        socket.send_bytes(msgpack_numpy.packb(_observation(1)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["model_version"] == 0
        assert api.request("DELETE", f"/v1/keys/{robot['id']}").status_code == 200
        socket.send_bytes(msgpack_numpy.packb(_observation(1)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["error"]["code"] == "invalid_key"
        with pytest.raises(WebSocketDisconnect) as closed:
            socket.receive_bytes()
    assert closed.value.code == 1008


def test_a_bug_behind_a_frame_is_an_internal_error_frame(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.serving import act as acting

    api.create_policy("arm", STATE_SCHEMA)
    with api.client.websocket_connect(PATH, headers=api.auth("robot")) as socket:
        socket.receive_bytes()
        real = acting.act
        monkeypatch.setattr(acting, "act", lambda *args: {}["boom"])
        socket.send_bytes(msgpack_numpy.packb(_observation(1)))
        error = msgpack_numpy.unpackb(socket.receive_bytes())["error"]
        assert error == {"code": "internal_error", "message": "internal error (KeyError)"}
        monkeypatch.setattr(acting, "act", real)
        socket.send_bytes(msgpack_numpy.packb(_observation(1)))
        assert msgpack_numpy.unpackb(socket.receive_bytes())["model_version"] == 0
