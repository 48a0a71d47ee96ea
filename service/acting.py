"""One act call as typed values, from the decoded body to the chunk and its timing.

The route decodes and predicts through ``act`` and gets an ActResult; metrics and the traffic
statistics read its fields, and the HTTP edge encodes it once, as JSON or msgpack, in the form the
request came in. Nothing here knows about the web framework.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from service.observations import MSGPACK, decode
from service.serving import Prediction, ServingPool, predict


@dataclass(frozen=True)
class ActTiming:
    """Server-side milliseconds: reading the body, the model, and the whole call."""

    decode_ms: float
    inference_ms: float
    total_ms: float


@dataclass(frozen=True)
class ActResult:
    """What policy ``policy`` answered one observation with; ``media_type`` is the request's."""

    policy: str
    media_type: str
    prediction: Prediction
    timing: ActTiming

    @property
    def encoding(self) -> str:
        """``msgpack`` or ``json``: the label of metrics and traffic statistics."""
        return "msgpack" if self.media_type == MSGPACK else "json"

    def adapters(self) -> dict[str, int | None]:
        """Per expandable layer, the adapter that ran (None: none did, or a base model's empty routing)."""
        return {
            str(layer): decision.get("adapter") if isinstance(decision, dict) else None
            for layer, decision in self.prediction.routing.items()
        }


def act(pool: ServingPool, policy: str, body: bytes, media_type: str, start: float) -> ActResult:
    """Decode ``body`` against the policy's schema, pick the model version and predict one chunk;
    ``start`` is when the request arrived (``time.perf_counter``)."""
    info = pool.info(policy)
    observation = decode(body, media_type, info.schema)
    batch = observation.batch(info.schema)
    decode_ms = (time.perf_counter() - start) * 1000
    prediction = predict(pool.model_for(info, observation.version), batch, observation.seed)
    total_ms = (time.perf_counter() - start) * 1000
    return ActResult(
        info.name, media_type, prediction, ActTiming(decode_ms, prediction.inference_ms, total_ms)
    )
