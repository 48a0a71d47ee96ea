"""The robot's endpoint: an observation in, an action chunk out, with routing and server timing.

Body decoding, the model lookup and inference run in one worker-thread hop, off the event loop."""

from __future__ import annotations

import time
from dataclasses import asdict

from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from service import acting, msgpack_numpy
from service.acting import ActResult
from service.api.deps import Services, require
from service.core.security import Principal, Role
from service.observations import MSGPACK, media_type
from service.schemas.act import ActRequest, ActRequestMsgpack, ActResponse, ActResponseMsgpack, Timing
from service.schemas.common import error_responses

router = APIRouter(prefix="/v1/policies/{policy}", tags=["act"])


# Schemas of the body forms FastAPI cannot derive (the route reads the raw body): the app adds them to
# the document's components (service.api.openapi), the route refers to them.
OPENAPI_MODELS: tuple[type[BaseModel], ...] = (ActRequest, ActRequestMsgpack, ActResponseMsgpack)


def _ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{model.__name__}"}


def _response(result: ActResult) -> Response:
    """The one encoding of an act result: an ActResponse, as JSON, or as msgpack with the chunk as a
    msgpack-numpy array, whichever the request was."""
    prediction = result.prediction
    reply = ActResponse(
        policy=result.policy,
        model_version=prediction.version,
        actions=prediction.actions.tolist(),
        routing=prediction.routing,
        novelty=prediction.novelty,
        timing=Timing(**asdict(result.timing)),
    )
    payload = reply.model_dump()
    if result.media_type == MSGPACK:
        payload["actions"] = prediction.actions
        return Response(msgpack_numpy.packb(payload), media_type=MSGPACK)
    return JSONResponse(payload)


@router.post(
    "/act",
    response_model=ActResponse,
    summary="Predict an action chunk",
    description="JSON in, JSON out; or msgpack-numpy in (Content-Type application/msgpack), msgpack out, "
    "with the state and images as arrays and the chunk as a float32 array.",
    responses={
        200: {"content": {MSGPACK: {"schema": _ref(ActResponseMsgpack)}}},
        **error_responses(401, 403, 404, 413, 415, 422, 503),
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": _ref(ActRequest),
                    "example": ActRequest.model_config["json_schema_extra"]["examples"][0],  # type: ignore[index]
                },
                MSGPACK: {"schema": _ref(ActRequestMsgpack)},
            },
        }
    },
)
async def act(policy: str, request: Request, _: Principal = Depends(require(Role.robot))) -> Response:
    start = time.perf_counter()
    svc: Services = request.app.state.services
    kind = media_type(request.headers.get("content-type"))
    body = await request.body()
    result = await run_in_threadpool(acting.act, svc.pool, policy, body, kind, start)
    svc.metrics.act_latency.labels(result.policy, result.encoding).observe(result.timing.total_ms / 1000)
    svc.metrics.inference_latency.labels(result.policy).observe(result.timing.inference_ms / 1000)
    svc.traffic.record(result)
    return _response(result)
