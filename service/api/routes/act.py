"""The robot's endpoint: an observation in, an action chunk out, with routing and server timing.

Body decoding, the model lookup and inference run in one worker-thread hop, off the event loop."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from service import msgpack_numpy
from service.api.deps import Services, require
from service.core.security import Principal, Role
from service.observations import MSGPACK, decode, media_type
from service.schemas.act import ActRequest, ActResponse
from service.schemas.common import error_responses
from service.serving import predict

router = APIRouter(prefix="/v1/policies/{policy}", tags=["act"])

_MSGPACK_SCHEMA = {
    "type": "string",
    "format": "binary",
    "description": "msgpack map with the keys of the JSON form; arrays as msgpack-numpy "
    "({'__ndarray__': true, 'data': bytes, 'dtype': '<f4', 'shape': [...]}), images as uint8 "
    "H x W x 3 arrays or PNG/JPEG bytes. The response is msgpack too.",
}


def _act(svc: Services, policy: str, body: bytes, content_type: str | None, start: float) -> dict[str, Any]:
    info = svc.pool.info(policy)
    observation = decode(body, content_type, info.schema)
    batch = observation.batch(info.schema)
    decode_ms = (time.perf_counter() - start) * 1000
    loaded = svc.pool.model_for(info, observation.version)
    prediction = predict(loaded, batch, observation.seed)
    total_ms = (time.perf_counter() - start) * 1000
    return {
        "policy": info.name,
        "model_version": prediction.version,
        "actions": prediction.actions,
        "routing": prediction.routing,
        "novelty": prediction.novelty,
        "timing": {"decode_ms": decode_ms, "inference_ms": prediction.inference_ms, "total_ms": total_ms},
    }


@router.post(
    "/act",
    response_model=ActResponse,
    summary="Predict an action chunk",
    responses=error_responses(401, 403, 404, 413, 415, 422, 503),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": ActRequest.model_json_schema(),
                    "example": ActRequest.model_config["json_schema_extra"]["examples"][0],  # type: ignore[index]
                },
                MSGPACK: {"schema": _MSGPACK_SCHEMA},
            },
        }
    },
)
async def act(policy: str, request: Request, _: Principal = Depends(require(Role.robot))) -> Response:
    start = time.perf_counter()
    svc: Services = request.app.state.services
    content_type = request.headers.get("content-type")
    kind = media_type(content_type)
    body = await request.body()
    result = await run_in_threadpool(_act, svc, policy, body, content_type, start)
    svc.metrics.act_latency.labels(result["policy"], "msgpack" if kind == MSGPACK else "json").observe(
        result["timing"]["total_ms"] / 1000
    )
    svc.metrics.inference_latency.labels(result["policy"]).observe(result["timing"]["inference_ms"] / 1000)
    request.app.state.act_traffic.record(result, "msgpack" if kind == MSGPACK else "json")
    if kind == MSGPACK:
        return Response(msgpack_numpy.packb(result), media_type=MSGPACK)
    result["actions"] = result["actions"].tolist()
    return JSONResponse(result)
