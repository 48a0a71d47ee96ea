"""The client's act POSTs on a kept-alive connection against the real app: the answers are the POST's
through httpx, and the server's errors keep their codes (the connection itself is tested in
client/tests/test_keepalive.py)."""

from __future__ import annotations

import numpy as np
import pytest

from clare_client import ClareClient, ClientError
from tests.test_client_socket import served_fixture  # noqa: F401  (fixture)
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

STATE = [0.1, -0.2, 0.3, 0.0]


def test_the_client_acts_on_the_kept_alive_connection(api: Api, served: str, monkeypatch) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    reference = ClareClient.from_httpx(api.client, api.keys["robot"]).act("arm", STATE, "push", seed=2)
    with ClareClient(served, api.keys["robot"]) as robot:
        monkeypatch.setattr(robot._http, "request", lambda *a, **k: pytest.fail("act went through httpx"))
        for encoding in ("msgpack", "json"):
            result = robot.act("arm", STATE, "push", seed=2, encoding=encoding)
            np.testing.assert_allclose(result.actions, reference.actions, atol=1e-6)
            assert result.model_version == reference.model_version
        with pytest.raises(ClientError) as unknown:
            robot.act("no-such-policy", STATE, "push")
        assert (unknown.value.status, unknown.value.code) == (404, "unknown_policy")
        with pytest.raises(ClientError) as malformed:
            robot.act("arm", [0.1], "push")
        assert malformed.value.status == 422
    with pytest.raises(ClientError) as refused:
        ClareClient(served, "not-a-key").act("arm", STATE, "push")
    assert (refused.value.status, refused.value.code) == (401, "invalid_key")
