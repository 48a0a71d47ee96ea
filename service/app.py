"""The FastAPI application factory: one call wires settings, registry, store, queue, models, metrics."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.types import Scope

from clare_client.protocol import Role
from service.api.deps import Services
from service.api.middleware import (
    BodyLimitMiddleware,
    HeadAsGetMiddleware,
    HostAndHeadersMiddleware,
    LatencyMiddleware,
    UploadGateMiddleware,
)
from service.api.openapi import install_openapi, operation_id
from service.api.routes import (
    adapters,
    datasets,
    discriminators,
    evaluations,
    exports,
    health,
    keys,
    policies,
    pretraining,
    stages,
)
from service.core.config import Settings
from service.core.errors import install_error_handlers
from service.core.logging import configure_logging
from service.core.metrics import Metrics
from service.dashboard.routes import install as install_dashboard
from service.jobs.queue import InProcessQueue, JobQueue
from service.registry import migrate
from service.registry.keys import KeyCache
from service.registry.session import session_factory
from service.registry.stages import queued_count
from service.serving import routes as act
from service.serving.batching import BatchSettings, ServingObserver
from service.serving.fast_path import ActPathMiddleware
from service.serving.pool import ServingPool
from service.serving.refresher import Refresher
from service.serving.traffic import ActTraffic
from service.store import ArtifactStore, make_store

log = logging.getLogger("clare.service")

DEV_MODE_BANNER = """
################################################################################
#  DEVELOPMENT MODE: authentication is OFF (--dev-no-auth).                    #
#  Every request is treated as an admin. Never expose this server to a network. #
################################################################################"""


def upload_role(scope: Scope) -> Role | None:
    """The role an upload route needs (its body may be as large as ``max_upload_bytes``), or None for
    every other request."""
    if scope.get("method") != "POST":
        return None
    path = scope.get("path", "")
    if path in ("/v1/policies/import", "/v1/pretraining"):
        return Role.admin
    if path.startswith("/v1/policies/") and path.endswith("/datasets"):
        return Role.operator
    return None


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    """The serving refresher runs while the app serves: it warms the models once the server listens."""
    refresher = app.state.refresher
    refresher.start()
    try:
        yield
    finally:
        refresher.stop()


def create_app(
    settings: Settings,
    *,
    store: ArtifactStore | None = None,
    queue: JobQueue | None = None,
    migrate_db: bool = True,
) -> FastAPI:
    """Build the API. ``queue`` defaults to an in-process one (no worker); ``migrate_db`` brings the
    registry to the newest schema first (a no-op when it is there already)."""
    configure_logging(settings.log_level)
    settings.ensure_dirs()
    if migrate_db:
        migrate.upgrade(settings.database_url)
    sessions = session_factory(settings.database_url)
    store = store if store is not None else make_store(settings)

    def queue_depth() -> int:
        with sessions() as session:
            return queued_count(session)

    metrics = Metrics(queue_depth=queue_depth)
    pool = ServingPool(
        sessions,
        store,
        settings.data_dir.expanduser() / "models",
        settings.serving_refresh_s,
        batching=BatchSettings(settings.act_batch_window_ms / 1000, settings.act_max_batch),
        observer=ServingObserver(metrics.observe_queue, metrics.observe_batch, metrics.observe_served),
        preload=settings.serving_preload,
    )
    services = Services(
        settings=settings,
        session_factory=sessions,
        store=store,
        queue=queue if queue is not None else InProcessQueue(),
        pool=pool,
        metrics=metrics,
        traffic=ActTraffic(),
        keys=KeyCache(),
        auth_enabled=not settings.dev_no_auth,
    )
    if settings.dev_no_auth:
        log.warning(DEV_MODE_BANNER)

    app = FastAPI(
        title="CLARE",
        version="1",
        summary="A robot policy that keeps learning new tasks without forgetting old ones.",
        description="Upload demonstrations, teach stages, and act. Every request but /healthz and /readyz "
        "needs `Authorization: Bearer <key>`; roles: robot (act), operator (datasets, stages), "
        "admin (policies, keys, everything), viewer (read). Errors are "
        '`{"error": {"code": ..., "message": ...}}`; `info.x-error-codes` lists every code.',
        generate_unique_id_function=operation_id,
        lifespan=_lifespan,
    )
    app.state.services = services
    app.state.refresher = Refresher(pool, settings.serving_refresh_s)  # run by the lifespan
    install_error_handlers(app)

    def body_limit(scope: Scope) -> int:
        return settings.max_upload_bytes if upload_role(scope) is not None else settings.max_request_bytes

    app.add_middleware(HeadAsGetMiddleware)
    app.add_middleware(ActPathMiddleware, route=act.post_route(), endpoint=act.act, role=act.ACT_ROLE)
    app.add_middleware(BodyLimitMiddleware, limit_for=body_limit)
    app.add_middleware(UploadGateMiddleware, role_for=upload_role)
    app.add_middleware(HostAndHeadersMiddleware, trusted=settings.trusted_host_list)
    app.add_middleware(LatencyMiddleware, metrics=metrics)

    app.include_router(health.router)
    routers = (
        policies,
        exports,
        datasets,
        stages,
        adapters,
        discriminators,
        evaluations,
        pretraining,
        act,
        keys,
    )
    for module in routers:
        app.include_router(module.router)
    install_dashboard(app)
    install_openapi(app, act.OPENAPI_MODELS)
    return app
