"""The Python client: the same chunks as the raw API in both encodings, API errors as exceptions, and
a reproducible chunk provider for simulated rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.client import ApiClientError, ClareClient, HttpChunks
from tests.test_service_support import (
    CAMERA_SCHEMA,
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

STATE = np.asarray([0.1, -0.2, 0.3, 0.0], np.float32)


@pytest.mark.parametrize("encoding", ["msgpack", "json"])
def test_client_act_matches_the_api(api: Api, encoding: str) -> None:
    api.create_policy("cam", CAMERA_SCHEMA)
    image = np.random.default_rng(0).integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    client = ClareClient(key=api.keys["robot"], encoding=encoding, http=api.client)  # type: ignore[arg-type]
    result = client.act("cam", STATE, "look", {"front": image}, seed=2)
    raw = api.request(
        "POST",
        "/v1/policies/cam/act",
        role="robot",
        json={
            "observation": {"observation.state": STATE.tolist(), "observation.images.front": image.tolist()},
            "task": "look",
            "seed": 2,
        },
    ).json()
    np.testing.assert_array_equal(result.actions, np.asarray(raw["actions"], np.float32))
    assert result.model_version == 0 and result.timing["total_ms"] > 0


def test_client_raises_the_api_error_codes(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    client = ClareClient(key=api.keys["robot"], http=api.client)
    with pytest.raises(ApiClientError) as error:
        client.act("arm", np.zeros(3, np.float32), "t")
    assert (error.value.status, error.value.code) == (422, "bad_shape")
    with pytest.raises(ApiClientError) as error:
        client.act("nope", STATE, "t")
    assert error.value.code == "unknown_policy"
    with pytest.raises(ApiClientError) as error:
        ClareClient(key=api.keys["viewer"], http=api.client).act("arm", STATE, "t")
    assert error.value.code == "forbidden"


def test_http_chunks_is_a_reproducible_chunk_provider(api: Api) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    provider = HttpChunks(ClareClient(key=api.keys["robot"], http=api.client), "arm", seed=10)
    batch = {"observation.state": torch.tensor(np.stack([STATE, -STATE])), "task": ["a", "b"]}
    first = provider(batch)
    assert first.shape == (2, 16, 2) and first.dtype == np.float32
    second = provider(batch)
    assert not np.array_equal(first, second)  # call k uses seed + k
    provider.reset()
    np.testing.assert_array_equal(provider(batch), first)
    single = ClareClient(key=api.keys["robot"], http=api.client).act("arm", -STATE, "b", seed=10)
    np.testing.assert_array_equal(first[1], single.actions)
