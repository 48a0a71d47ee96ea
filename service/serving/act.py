"""One act call as typed values, from the decoded body to the chunk and its timing.

The route decodes and predicts through ``act`` and gets an ActResult; metrics and the traffic
statistics read its fields, and the HTTP edge encodes it once, as JSON or msgpack, in the form the
request came in. Nothing here knows about the web framework.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from clare.continual.novelty import NOVELTY_THRESHOLD
from clare_client.models import SocketMetadata, Timing
from service.serving.batching import Prediction
from service.serving.observations import MSGPACK, Observation, decode
from service.serving.pool import PolicyInfo, ServingPool
from service.serving.traffic import ActCall


@dataclass(frozen=True)
class ActResult:
    """What policy ``policy`` answered one observation with; ``media_type`` is the request's."""

    policy: str
    media_type: str
    prediction: Prediction
    timing: Timing  # reading the body, the model, the whole call; waiting for the batch, its size
    ignored: list[str] = field(default_factory=list)  # features sent that the policy does not use

    @property
    def encoding(self) -> str:
        """``msgpack``, ``json`` or ``openpi``: the label of metrics and traffic statistics."""
        if self.media_type == OPENPI:
            return "openpi"
        return "msgpack" if self.media_type == MSGPACK else "json"

    def novelty(self) -> dict[str, Any]:
        """The score, whether it flags the observation as novel, and the threshold it is read against."""
        score = self.prediction.novelty
        return {
            "novelty": None if score is None else float(score),
            "novel": None if score is None else bool(score >= NOVELTY_THRESHOLD),
            "novelty_threshold": NOVELTY_THRESHOLD,
        }

    def adapters(self) -> dict[str, int | None]:
        """Per expandable layer, the adapter that ran (None: none did, or a base model's empty routing)."""
        return {
            str(layer): decision.get("adapter") if isinstance(decision, dict) else None
            for layer, decision in self.prediction.routing.items()
        }

    def call(self, at: float | None = None) -> ActCall:
        """What the traffic statistics keep of this answer (``at``: unix seconds, default now)."""
        return ActCall(
            at=time.time() if at is None else at,
            version=self.prediction.version,
            encoding=self.encoding,
            total_ms=self.timing.total_ms,
            inference_ms=self.timing.inference_ms,
            novelty=self.prediction.novelty,
            adapters=self.adapters(),
            novel=self.novelty()["novel"],
        )


OPENPI = "application/x-openpi"  # the media type an ActResult of the openpi socket carries


def act(pool: ServingPool, policy: str, body: bytes, media_type: str, start: float) -> ActResult:
    """Decode ``body`` against the policy's schema, pick the model version and predict one chunk in
    that version's next batch; ``start`` is when the request arrived (``time.perf_counter``)."""
    info = pool.info(policy)
    return predict(pool, info, decode(body, media_type, info.schema), media_type, start)


def predict(
    pool: ServingPool, info: PolicyInfo, observation: Observation, media_type: str, start: float
) -> ActResult:
    """One chunk for a decoded ``observation`` of policy ``info``, in its version's next batch."""
    batch = observation.batch(info.schema)
    decode_ms = (time.perf_counter() - start) * 1000
    prediction = pool.model_for(info, observation.version).batcher.predict(batch, observation.seed)
    total_ms = (time.perf_counter() - start) * 1000
    return ActResult(
        info.name,
        media_type,
        prediction,
        Timing(decode_ms, prediction.inference_ms, total_ms, prediction.queue_ms, prediction.batch_size),
        observation.ignored,
    )


def handshake(pool: ServingPool, policy: str) -> SocketMetadata:
    """What a persistent (websocket) connection announces first, as openpi-style robot clients expect:
    the policy, the version serving now, its feature schema and the chunk it answers with, with that
    version loaded (so the first act does not wait for it)."""
    info = pool.info(policy)
    loaded = pool.model_for(info, None)
    config = getattr(loaded.model, "base", loaded.model).config
    return SocketMetadata(
        info.name, loaded.version, info.schema.to_dict(), config.chunk_size, config.n_action_steps
    )
