"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from service.api.deps import ServicesDep, Viewer
from service.core.errors import error_response
from service.registry import policies
from service.schemas.common import error_responses

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Database and store reachable, models loaded (503 while warming)",
    responses=error_responses(503),
)
def readyz(svc: ServicesDep, request: Request) -> JSONResponse:
    problems: list[str] = []
    base_keys: list[tuple[str, str]] = []
    try:
        with svc.session_factory() as session:
            policies.ping(session)
            base_keys = [(p.name, p.base_artifact) for p in policies.listed(session)]
    except Exception as error:  # noqa: BLE001 - any failure means "not ready"
        problems.append(f"database: {error}")
    try:
        svc.store.ping()
        problems += [
            f"policy {name!r}: base checkpoint missing"
            for name, key in base_keys
            if not svc.store.exists(key)
        ]
    except Exception as error:  # noqa: BLE001
        problems.append(f"artifact store: {error}")
    problems += [f"policy {pid}: {message}" for pid, message in svc.pool.errors().items()]
    warming = request.app.state.refresher.warming
    if warming:
        problems.append(f"warming: loading the models of {', '.join(map(repr, warming))}")
    if problems:
        return error_response(503, "not_ready", "; ".join(problems))
    return JSONResponse({"status": "ready", "policies": len(base_keys)})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(svc: ServicesDep, _: Viewer) -> Response:
    return Response(svc.metrics.render(), media_type=CONTENT_TYPE_LATEST)
