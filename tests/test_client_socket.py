"""The Python client's persistent act connection: used when asked (the handshake is kept, the answers
are the POST's), reopened after the server closed it, and HTTP when no websocket can be opened."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from clare_client import ClareClient, ClientError
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)
from tests.test_worker_serve import on_loopback

STATE = [0.1, -0.2, 0.3, 0.0]


@pytest.fixture(name="served")
def served_fixture(api: Api) -> Iterator[str]:
    """The test app on a real loopback port (websockets need a socket), as its base URL."""
    with on_loopback(api.app) as port:
        yield f"http://127.0.0.1:{port}"


def test_act_over_the_websocket_when_asked(api: Api, served: str) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    with ClareClient(served, api.keys["robot"], act_transport="websocket") as robot:
        metadata = robot.act_metadata("arm")  # before any act: it opens the connection
        assert metadata.model_version == 0 and metadata.chunk_size == 16 and metadata.policy == "arm"
        assert robot._sockets["arm"].metadata is metadata
        chunk = robot.act("arm", STATE, "push", seed=2)
        assert robot.act_metadata("arm") is metadata  # the same connection
        over_http = ClareClient(served, api.keys["robot"]).act("arm", STATE, "push", seed=2)
        np.testing.assert_array_equal(chunk.actions, over_http.actions)
        assert chunk.routing == over_http.routing and chunk.model_version == 0
        with pytest.raises(ClientError) as error:
            robot.act("arm", STATE[:2], "push")
        assert error.value.code == "bad_shape"
        assert robot.act("arm", STATE, "push", seed=2).actions.tolist() == chunk.actions.tolist()

        robot._sockets["arm"]._connection.close()  # the server went away meanwhile
        assert robot.act("arm", STATE, "push", seed=2).actions.tolist() == chunk.actions.tolist()
        assert robot.act_metadata("arm") is not metadata  # a new connection, with a new handshake

        with pytest.raises(ClientError) as unknown:
            robot.act("nope", STATE, "push")
        assert unknown.value.code == "unknown_policy"


def test_falls_back_to_http_without_a_websocket(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    robot = ClareClient.from_httpx(api.client, api.keys["robot"], act_transport="websocket")
    chunk = robot.act("arm", STATE, "push", seed=2)  # the TestClient's host has no socket to open
    assert chunk.actions.shape == (16, 2) and robot._sockets == {}
    metadata = robot.act_metadata("arm")  # over HTTP instead
    assert (metadata.policy, metadata.model_version, metadata.chunk_size) == ("arm", 0, 16)
    assert metadata.feature_schema == STATE_SCHEMA.to_dict()
    reference = ClareClient.from_httpx(api.client, api.keys["robot"]).act("arm", STATE, "push", seed=2)
    np.testing.assert_array_equal(chunk.actions, reference.actions)


def test_goes_back_to_the_websocket_once_the_server_offers_it(
    api: Api, served: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from clare_client import http

    api.create_policy("arm", STATE_SCHEMA)
    robot = ClareClient(served, api.keys["robot"], act_transport="websocket")
    opened = http.ActSocket
    monkeypatch.setattr(http, "ActSocket", lambda *a: (_ for _ in ()).throw(http.SocketUnavailable("down")))
    assert robot.act("arm", STATE, "push", seed=2).actions.shape == (16, 2)  # by HTTP meanwhile
    assert robot._sockets == {}
    monkeypatch.setattr(http, "ActSocket", opened)
    robot.act("arm", STATE, "push", seed=2)
    assert robot._sockets == {}  # not retried on every call
    robot._socket_retry_at = 0.0  # the retry time has come
    robot.act("arm", STATE, "push", seed=2)
    assert "arm" in robot._sockets
    robot.close()
    with pytest.raises(ValueError, match="act_transport"):
        ClareClient.from_httpx(api.client, act_transport="carrier-pigeon")  # type: ignore[arg-type]
