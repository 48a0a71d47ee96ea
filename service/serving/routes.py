"""The robot's endpoint: an observation in, an action chunk out, with routing and server timing; as an
HTTP POST, or as frames on a persistent websocket.

Body decoding and the model lookup run in one worker-thread hop, off the event loop; the request then
waits there for its version's next batched model call (service.serving.batching). The POST's endpoint is
called by service.serving.fast_path ahead of the router (FastAPI's routing and dependency resolution cost
as much as the rest of the HTTP edge); its route here is the act operation of the OpenAPI document.
The act metrics are recorded once the answer is sent."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel
from starlette.background import BackgroundTask
from starlette.types import Message

from clare_client import msgpack_numpy
from clare_client.protocol import Role
from service.api.deps import Services, ServicesDep, authenticate, bearer_key, require
from service.core.errors import ApiError, error_body
from service.core.security import Principal
from service.schemas.act import (
    ActRequest,
    ActRequestMsgpack,
    ActResponse,
    ActResponseMsgpack,
    ActSocketMetadata,
)
from service.schemas.common import error_responses
from service.serving import act as acting
from service.serving import openpi, openpi_codec
from service.serving.act import OPENPI, ActResult
from service.serving.observations import JSON, MSGPACK, media_type

log = logging.getLogger("clare.service.act")

router = APIRouter(prefix="/v1/policies/{policy}", tags=["act"])
ACT_ROLE = Role.robot  # the role an act key must hold, on the POST, the websocket and the fast path

# Close codes of the websocket (RFC 6455): a refused connection, and a server that cannot serve now.
CLOSE_POLICY_VIOLATION = 1008
CLOSE_TRY_AGAIN_LATER = 1013


# Schemas of the body forms FastAPI cannot derive (the route reads the raw body): the app adds them to
# the document's components (service.api.openapi), the route refers to them.
OPENAPI_MODELS: tuple[type[BaseModel], ...] = (
    ActRequest,
    ActRequestMsgpack,
    ActResponseMsgpack,
    ActSocketMetadata,
)


def _ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{model.__name__}"}


def _payload(result: ActResult) -> dict[str, Any]:
    """The one encoding of an act result: an ActResponse's fields (tests hold it to that schema), with
    the chunk as a float32 array for a msgpack request and as lists for a JSON one. Built as a plain
    dict, not through the pydantic model: validating values the server made itself cost 0.1 ms of
    every act."""
    prediction = result.prediction
    return {
        "policy": result.policy,
        "model_version": prediction.version,
        "actions": prediction.actions if result.media_type == MSGPACK else prediction.actions.tolist(),
        "routing": prediction.routing,
        **result.novelty(),
        "ignored_features": list(result.ignored),
        "timing": dict(vars(result.timing)),
    }


def _response(svc: Services, result: ActResult) -> Response:
    """The answer, with the act's metrics recorded once it is sent (off the robot's wait)."""
    record = BackgroundTask(_record, svc, result)
    if result.media_type == MSGPACK:
        return Response(msgpack_numpy.packb(_payload(result)), media_type=MSGPACK, background=record)
    return JSONResponse(_payload(result), background=record)


def _record(svc: Services, result: ActResult) -> None:
    svc.metrics.act_latency.labels(result.policy, result.encoding).observe(result.timing.total_ms / 1000)
    svc.metrics.inference_latency.labels(result.policy).observe(result.timing.inference_ms / 1000)
    svc.traffic.record(result.policy, result.call())


@router.post(
    "/act",
    response_model=ActResponse,
    summary="Predict an action chunk",
    description="JSON in, JSON out; or msgpack-numpy in (Content-Type application/msgpack), msgpack out, "
    "with the state and images as arrays and the chunk as a float32 array. Requests arriving together "
    "share one batched model call (timing.batch_size, timing.queue_ms), each answered as if alone. The "
    "same exchange runs over a persistent websocket at /v1/policies/{policy}/act/ws: its first frame is "
    "an ActSocketMetadata, then each msgpack (or JSON text) frame is answered like this POST.",
    responses={
        200: {"content": {MSGPACK: {"schema": _ref(ActResponseMsgpack)}}},
        **error_responses(
            401,
            403,
            404,
            413,
            415,
            422,
            503,
            invalid=(
                "malformed_body",
                "missing_feature",
                "unknown_feature",
                "out_of_range",
                "bad_dtype",
                "bad_shape",
                "bad_image",
                "non_finite",
                "non_finite_actions",
            ),
        ),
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
async def act(policy: str, request: Request, _: Principal = Depends(require(ACT_ROLE))) -> Response:
    start = time.perf_counter()
    svc: Services = request.app.state.services
    kind = media_type(request.headers.get("content-type"))
    body = await request.body()
    result = await run_in_threadpool(acting.act, svc.pool, policy, body, kind, start)
    return _response(svc, result)


def post_route() -> APIRoute:
    """The act POST's route: its path pattern for the fast path (service.serving.fast_path)."""
    return next(r for r in router.routes if isinstance(r, APIRoute) and r.endpoint is act)


async def _send_error(websocket: WebSocket, error: ApiError, binary: bool) -> None:
    body = error_body(error.code, error.message)
    if binary:
        await websocket.send_bytes(msgpack_numpy.packb(body))
    else:
        await websocket.send_text(json.dumps(body))


async def _frames(websocket: WebSocket) -> AsyncIterator[Message]:
    """The client's frames, until it disconnects."""
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        yield message


async def _admit_frame(svc: Services, key: str | None, frame: bytes) -> None:
    """A 413 for a frame beyond the request limit; the 401 or 403 of a key revoked meanwhile (it stops
    within the key cache's TTL)."""
    limit = svc.settings.max_request_bytes
    if len(frame) > limit:
        raise ApiError(413, "body_too_large", f"frame exceeds the limit of {limit} bytes")
    await authenticate(svc, key, ACT_ROLE)


async def _close_if_refused(websocket: WebSocket, error: ApiError) -> bool:
    """Close the connection where ``error`` refuses the key (401, 403): True then, and it ends."""
    if error.status not in (401, 403):
        return False
    await websocket.close(code=CLOSE_POLICY_VIOLATION, reason=error.code)
    return True


@router.get(
    "/act/metadata",
    response_model=ActSocketMetadata,
    summary="What act answers with now: the version serving, the features, the chunk",
    description="The act websocket's first frame, over HTTP (robot role), with that version loaded.",
    responses=error_responses(401, 403, 404, 503),
)
def act_metadata(
    policy: str, svc: ServicesDep, _: Annotated[Principal, Depends(require(ACT_ROLE))]
) -> ActSocketMetadata:
    return ActSocketMetadata(**asdict(acting.handshake(svc.pool, policy)))


@router.websocket("/act/ws")
async def act_websocket(policy: str, websocket: WebSocket) -> None:
    """A persistent act connection (openpi-style). Send ``Authorization: Bearer <key>`` (robot role)
    with the upgrade. The server's first frame is an ActSocketMetadata (msgpack); then every binary frame
    is an ActRequestMsgpack answered by an ActResponseMsgpack, and every text frame an ActRequest (JSON)
    answered by an ActResponse, each like the POST. A bad observation is answered by an ErrorResponse
    frame and the connection stays open; a refused key or an unknown policy gets an ErrorResponse frame
    and close code 1008 (so does a key revoked meanwhile), a model that cannot be loaded 1013."""
    svc: Services = websocket.app.state.services
    key = bearer_key(websocket.headers.get("authorization"))
    await websocket.accept()
    try:
        await authenticate(svc, key, ACT_ROLE)
        metadata = await run_in_threadpool(acting.handshake, svc.pool, policy)
    except ApiError as error:
        await _send_error(websocket, error, binary=True)
        code = CLOSE_TRY_AGAIN_LATER if error.status == 503 else CLOSE_POLICY_VIOLATION
        await websocket.close(code=code, reason=error.code)
        return
    await websocket.send_bytes(msgpack_numpy.packb(ActSocketMetadata(**asdict(metadata)).model_dump()))
    try:
        async for message in _frames(websocket):
            start = time.perf_counter()
            binary = message.get("bytes") is not None
            body = message["bytes"] if binary else (message.get("text") or "").encode()
            try:
                await _admit_frame(svc, key, body)
                kind = MSGPACK if binary else JSON
                result = await run_in_threadpool(acting.act, svc.pool, policy, body, kind, start)
            except ApiError as error:
                await _send_error(websocket, error, binary)
                if await _close_if_refused(websocket, error):
                    return
                continue
            except Exception as error:  # a bug: the frame gets what the POST's 500 would, the link stays
                log.exception("act websocket of %s", policy)
                internal = ApiError(500, "internal_error", f"internal error ({type(error).__name__})")
                await _send_error(websocket, internal, binary)
                continue
            payload = _payload(result)
            if binary:
                await websocket.send_bytes(msgpack_numpy.packb(payload))
            else:
                await websocket.send_text(json.dumps(payload))
            _record(svc, result)
    except WebSocketDisconnect:
        log.debug("act websocket of %s closed by the client", policy)


OPENPI_SCHEMES = ("api-key", "bearer")  # openpi's client sends "Authorization: Api-Key <key>"


async def _openpi_error(websocket: WebSocket, error: ApiError) -> None:
    """An openpi client takes a string frame for an error and raises it with this text."""
    await websocket.send_text(f"{error.code}: {error.message}")


@router.websocket("/openpi")
async def openpi_websocket(
    policy: str, websocket: WebSocket, version: int | None = Query(default=None, ge=0)
) -> None:
    """openpi's websocket protocol, for robots that run ``openpi_client.WebsocketClientPolicy``
    unchanged (connect with ``host="ws://HOST:PORT/v1/policies/POLICY/openpi"``, ``port=None``,
    ``api_key=KEY``; the key needs the robot role). The first frame is the metadata (the policy, its
    version, features, action horizon and key mapping); every frame the client sends is an
    observation dict in openpi's msgpack-numpy, mapped onto the policy's features
    (``service.serving.openpi``) and answered with ``actions`` and what the act POST says; a bad
    frame is answered by a string frame, ``code: message``, and the connection stays open. A refused
    key or an unknown policy refuses the upgrade (HTTP 403); ``?version=N`` pins a model version."""
    svc: Services = websocket.app.state.services
    key = bearer_key(websocket.headers.get("authorization"), OPENPI_SCHEMES)
    try:
        await authenticate(svc, key, ACT_ROLE)
        info = await run_in_threadpool(svc.pool.info, policy)
        mapping = openpi.mapping_for(info.schema, info.openpi_mapping)
        handshake = await run_in_threadpool(acting.handshake, svc.pool, policy)
    except ApiError as error:
        log.info("openpi connection to %s refused: %s", policy, error.code)
        await websocket.close(code=CLOSE_POLICY_VIOLATION, reason=error.code)
        return
    await websocket.accept()
    await websocket.send_bytes(openpi_codec.pack(openpi.metadata(handshake, mapping)))
    try:
        async for message in _frames(websocket):
            start = time.perf_counter()
            try:
                frame = message.get("bytes")
                if frame is None:
                    raise ApiError(422, "malformed_body", "send observations as binary msgpack frames")
                await _admit_frame(svc, key, frame)
                result = await run_in_threadpool(_openpi_act, svc, policy, frame, version, start)
            except ApiError as error:
                await _openpi_error(websocket, error)
                if await _close_if_refused(websocket, error):
                    return
                continue
            except Exception as error:  # a bug: the frame gets what the POST's 500 would, the link stays
                log.exception("openpi websocket of %s", policy)
                await _openpi_error(websocket, ApiError(500, "internal_error", type(error).__name__))
                continue
            await websocket.send_bytes(openpi_codec.pack(openpi.reply(result)))
            _record(svc, result)
    except WebSocketDisconnect:
        log.debug("openpi websocket of %s closed by the client", policy)


def _openpi_act(svc: Services, policy: str, frame: bytes, version: int | None, start: float) -> ActResult:
    info = svc.pool.info(policy)
    try:
        raw = openpi_codec.unpack(frame)
    except openpi_codec.OpenpiFrameError as error:
        raise ApiError(422, "malformed_body", str(error)) from error
    mapping = openpi.mapping_for(info.schema, info.openpi_mapping)
    observation = openpi.observation(raw, info.schema, mapping, version)
    return acting.predict(svc.pool, info, observation, OPENPI, start)
