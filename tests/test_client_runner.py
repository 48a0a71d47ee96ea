"""The action-chunk runner against the real app: the chunks are the act route's (the runner itself
is tested in client/tests/test_runner.py)."""

from __future__ import annotations

import numpy as np

from clare_client import ActionChunkRunner, ClareClient
from tests.test_service_support import (
    STATE_SCHEMA,
    TINY,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)


def test_runner_against_the_real_app(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA, overrides=TINY)
    client = ClareClient.from_httpx(api.client, api.keys["robot"])
    expected = client.act("arm", [0.1, 0.2, 0.3, 0.4], "push", seed=0).actions
    with ActionChunkRunner.for_policy(client, "arm", "push", seed=0, refill_threshold=0) as runner:
        actions = [runner.step({"state": np.asarray([0.1, 0.2, 0.3, 0.4])}) for _ in range(len(expected) + 1)]
    np.testing.assert_array_equal(np.stack(actions[: len(expected)]), expected)
    np.testing.assert_array_equal(actions[-1], expected[0])  # same seed and observation: same chunk
    assert runner.stats.requests == 2 and len(runner.stats.server_ms) == 2
