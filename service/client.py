"""A Python client of the act endpoint for robots and evaluators: msgpack-numpy by default, errors as
exceptions with the API's codes, and a chunk provider for clare.sim rollouts."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Literal

import httpx
import numpy as np

from clare.data.schema import IMAGE_PREFIX, STATE, TASK
from service import msgpack_numpy

Encoding = Literal["msgpack", "json"]


class ApiClientError(RuntimeError):
    """A 4xx/5xx answer: ``code`` is the API's machine-readable error code."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message


@dataclass(frozen=True)
class ActResult:
    actions: np.ndarray  # (H, A) float32
    model_version: int
    routing: dict[str, Any]
    novelty: float | None
    timing: dict[str, float]


class ClareClient:
    """Keeps one HTTP connection open; pass ``http`` to reuse a client (a TestClient in tests)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        key: str | None = None,
        *,
        encoding: Encoding = "msgpack",
        timeout_s: float = 30.0,
        http: httpx.Client | None = None,
    ) -> None:
        self.encoding = encoding
        self._headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._owned = http is None
        self._http = http if http is not None else httpx.Client(base_url=base_url, timeout=timeout_s)

    def __enter__(self) -> ClareClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owned:
            self._http.close()

    def act(
        self,
        policy: str,
        state: np.ndarray,
        task: str,
        images: dict[str, np.ndarray] | None = None,
        *,
        version: int | None = None,
        seed: int | None = None,
    ) -> ActResult:
        """One action chunk for one observation (state (S,), images camera -> (H, W, 3) uint8)."""
        observation: dict[str, Any] = {STATE: np.asarray(state, dtype=np.float32)}
        for cam, image in (images or {}).items():
            observation[f"{IMAGE_PREFIX}{cam}"] = np.asarray(image, dtype=np.uint8)
        body = {"observation": observation, "task": task, "version": version, "seed": seed}
        if self.encoding == "msgpack":
            content, media = msgpack_numpy.packb(body), "application/msgpack"
        else:
            body["observation"] = {k: v.tolist() for k, v in observation.items()}
            content, media = json.dumps(body).encode(), "application/json"
        response = self._http.post(
            f"/v1/policies/{policy}/act", content=content, headers={**self._headers, "Content-Type": media}
        )
        if response.status_code >= 400:
            try:
                error = response.json()["error"]
            except (ValueError, KeyError, TypeError):
                error = {"code": "http_error", "message": response.text[:500]}
            raise ApiClientError(response.status_code, error["code"], error["message"])
        data = msgpack_numpy.unpackb(response.content) if self.encoding == "msgpack" else response.json()
        return ActResult(
            actions=np.asarray(data["actions"], dtype=np.float32),
            model_version=int(data["model_version"]),
            routing=data["routing"],
            novelty=data["novelty"],
            timing=data["timing"],
        )


class HttpChunks:
    """The act endpoint as a clare.sim chunk provider: batch -> (B, H, A), one request per sample.

    Like clare.sim.rollout.PolicyChunks, call k of an evaluation seeds its noise with ``seed + k`` (every
    sample of that call alike), so evaluations through the service are reproducible too.
    """

    def __init__(self, client: ClareClient, policy: str, seed: int = 0, version: int | None = None) -> None:
        self.client = client
        self.policy = policy
        self.seed = seed
        self.version = version
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def __call__(self, batch: dict[str, Any]) -> np.ndarray:
        states = np.asarray(batch[STATE], dtype=np.float32)
        cameras = {
            k[len(IMAGE_PREFIX) :]: np.asarray(v) for k, v in batch.items() if k.startswith(IMAGE_PREFIX)
        }
        chunks = [
            self.client.act(
                self.policy,
                states[i],
                batch[TASK][i],
                {cam: images[i] for cam, images in cameras.items()},
                version=self.version,
                seed=self.seed + self.calls,
            ).actions
            for i in range(states.shape[0])
        ]
        self.calls += 1
        return np.stack(chunks)
