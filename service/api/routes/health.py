"""Liveness, readiness and metrics.

``/readyz`` answers anyone with a status only (``ready``, ``degraded``, or a 503 ``not_ready``): what a
load balancer or container health check needs, and nothing about the deployment. A viewer key (or any
role that may read) adds the reasons and the counts: policies, and the workers' heartbeats
(``service.registry.workers``). Where jobs go to workers (the Celery queue), a job queue that no live,
connected worker consumes makes the deployment not ready; a dead or disconnected worker whose queues
others still consume makes it degraded.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from service.api.deps import MayRead, ServicesDep, Viewer
from service.core.errors import error_response
from service.core.outage import registry_outage
from service.jobs.queue import JOB_QUEUES
from service.registry import policies, workers
from service.schemas.common import error_responses

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Database and store reachable, models loaded (503 while warming), workers consuming every queue",
    description="Anyone gets the status; a key that may read (viewer, operator, admin) also gets the "
    "problems, the number of policies and the workers' heartbeats.",
    responses=error_responses(503),
)
def readyz(svc: ServicesDep, reader: MayRead, request: Request) -> JSONResponse:
    blocking: list[str] = []
    base_keys: list[tuple[str, str]] = []
    readiness: workers.Readiness | None = None
    try:
        with svc.session_factory() as session:
            policies.ping(session)
            base_keys = [(p.name, p.base_artifact) for p in policies.listed(session)]
            if svc.queue.workers_expected:
                readiness = workers.assess(session, JOB_QUEUES, time.time(), svc.settings.worker_heartbeat_s)
        registry_outage.ok()
    except Exception as error:  # noqa: BLE001 - any failure means "not ready"
        blocking.append(f"database: {error}")
    try:
        svc.store.ping()
        blocking += [
            f"policy {name!r}: base checkpoint missing"
            for name, key in base_keys
            if not svc.store.exists(key)
        ]
    except Exception as error:  # noqa: BLE001
        blocking.append(f"artifact store: {error}")
    blocking += [f"policy {pid}: {message}" for pid, message in svc.pool.errors().items()]
    warming = request.app.state.refresher.warming
    if warming:
        blocking.append(f"warming: loading the models of {', '.join(map(repr, warming))}")
    degrading: list[str] = []
    if readiness is not None:
        blocking += readiness.blocking
        degrading = readiness.degrading
    if blocking:
        if reader:
            message = "; ".join(blocking + degrading)
        elif warming and len(blocking) == 1:
            message = "warming: loading the models"
        else:
            message = "not ready (a viewer key gets the reasons)"
        return error_response(503, "not_ready", message)
    body: dict[str, Any] = {"status": "degraded" if degrading else "ready"}
    if reader:
        body["problems"] = degrading
        body["policies"] = len(base_keys)
        if readiness is not None:
            body["workers"] = [
                {"name": w.name, "state": w.state.value, "queues": w.queues, "seen_s_ago": w.seen_s_ago}
                for w in readiness.workers
            ]
    return JSONResponse(body)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(svc: ServicesDep, _: Viewer) -> Response:
    return Response(svc.metrics.render(), media_type=CONTENT_TYPE_LATEST)
