"""The dashboard's pages and the small JSON endpoint their live-progress script polls."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from starlette.responses import RedirectResponse, Response

from clare.continual.novelty import NOVELTY_THRESHOLD
from clare_client.protocol import PENDING, Role
from service.api.deps import Services
from service.core.security import allows
from service.dashboard import access, render, sessions, view
from service.registry import policies, stages
from service.serving.traffic import TrafficSummary

router = APIRouter(prefix="/dashboard", include_in_schema=False)

RECENT_CALLS = 25


def _json_refusal(status: int, text: str) -> Response:
    code = "missing_key" if status == 401 else "forbidden"
    return JSONResponse({"error": {"code": code, "message": text}}, status_code=status)


def _login_page(request: Request) -> access.Refusal:
    next_path = access.safe_next(request.url.path)
    return lambda status, text: render.message(status, text, login=status == 401, next_path=next_path)


def _summary_json(summary: TrafficSummary) -> dict[str, Any]:
    return {
        "count": summary.count,
        "latency_p50_ms": summary.latency_p50_ms,
        "latency_p95_ms": summary.latency_p95_ms,
        "novelty_mean": summary.novelty_mean,
        "total": summary.total,
        "novel_count": summary.novel_count,
        "scored_count": summary.scored_count,
    }


def _page(request: Request) -> int | None:
    """The ``page`` asked for: 0 when none is (the newest), None when it is not a whole number >= 1."""
    text = request.query_params.get("page")
    if text is None:
        return 0
    return int(text) if text.isdigit() and 0 < int(text) < 2**31 else None


@router.get("")
async def index(request: Request) -> Response:
    principal = await access.check(request, _login_page(request), _login_page(request))
    svc: Services = request.app.state.services

    def load() -> tuple[list[view.PolicySummary], list[view.PretrainingView]]:
        with svc.session_factory() as session:
            return view.policy_summaries(session), view.pretraining_jobs(session)

    policies, pretraining = await run_in_threadpool(load)
    return render.page(
        "index.html",
        policies=policies,
        pretraining=pretraining,
        calls={p.name: svc.traffic.total(p.name) for p in policies},
        kept=svc.traffic.capacity,
        principal=principal,
        auth=svc.auth_enabled,
    )


@router.get("/policies/{name}")
async def policy(request: Request, name: str) -> Response:
    principal = await access.check(request, _login_page(request), _login_page(request))
    svc: Services = request.app.state.services

    page = _page(request)
    if page is None:
        return render.message(422, "page must be a whole number from 1")

    def load() -> view.PolicyPage | None:
        with svc.session_factory() as session:
            row = policies.by_name(session, name)
            return None if row is None else view.policy_page(session, row, page or None)

    data = await run_in_threadpool(load)
    if data is None:
        return render.message(404, f"there is no policy named {name!r}")
    summary = svc.traffic.summary(name)
    scored = data.matrix.metrics()
    return render.page(
        "policy.html",
        p=data,
        now=datetime.now(UTC),
        metrics=scored[0] if scored else None,
        metrics_stages=scored[1] if scored else 0,
        traffic=summary,
        recent=summary.calls[:RECENT_CALLS],
        threshold=NOVELTY_THRESHOLD,
        principal=principal,
        auth=svc.auth_enabled,
        can_operate=allows(principal.role, Role.operator),
        z_columns=view.Z_COLUMNS,
    )


@router.get("/policies/{name}/live")
async def live(request: Request, name: str) -> Response:
    """Stage statuses and progress, and the act traffic headline, for the page's polling script."""
    await access.check(request, _json_refusal)
    svc: Services = request.app.state.services

    page = _page(request)
    if page is None:
        return JSONResponse(
            {"error": {"code": "validation_error", "message": "page must be a whole number from 1"}},
            status_code=422,
        )

    def load() -> tuple[int, list[view.StageView], bool] | None:
        with svc.session_factory() as session:
            row = policies.by_name(session, name)
            if row is None:
                return None
            counted = stages.counts(session, row.id)
            _, window = view.stage_window(sum(counted.values()), page or None)
            pending = any(counted.get(status, 0) for status in PENDING)
            return row.current_version, view.stage_views(session, row.id, window), pending

    data = await run_in_threadpool(load)
    if data is None:
        return JSONResponse(
            {"error": {"code": "unknown_policy", "message": f"no policy named {name!r}"}}, status_code=404
        )
    version, shown, pending = data
    now = datetime.now(UTC)
    return JSONResponse(
        {
            "policy": name,
            "version": version,
            "pending": pending,
            "stages": [s.live(now) for s in shown],
            "traffic": _summary_json(svc.traffic.summary(name)),
        },
        headers={"Cache-Control": "no-store"},
    )


@router.post("/login")
async def login(request: Request) -> Response:
    form = await request.form()
    key = str(form.get("key") or "").strip()
    next_path = access.safe_next(str(form.get("next") or ""))
    svc: Services = request.app.state.services
    principal = await access.principal_for(svc, key) if key else None
    if principal is None:
        text = "enter an API key" if not key else "that API key is unknown or revoked"
        return render.message(401, text, login=True, next_path=next_path)
    if not allows(principal.role, Role.viewer):
        return render.message(403, f"a {principal.role.value} key may not read the dashboard")
    return await access.signed_in(RedirectResponse(next_path, 303), request, principal)


@router.post("/logout")
async def logout(request: Request) -> Response:
    token = request.cookies.get(access.COOKIE)
    if token:
        svc: Services = request.app.state.services
        await run_in_threadpool(sessions.close_session, svc.session_factory, token)
    response = RedirectResponse(access.COOKIE_PATH, 303)
    response.delete_cookie(access.COOKIE, path=access.COOKIE_PATH)
    return response


async def _answer(_: Request, error: Exception) -> Response:
    assert isinstance(error, access.DashboardResponse)
    return error.response


def install(app: FastAPI) -> None:
    """Serve the dashboard from ``app``."""
    app.add_exception_handler(access.DashboardResponse, _answer)
    app.include_router(router)
