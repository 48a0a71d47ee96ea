"""The dashboard in a real browser: Debian's headless Chromium, driven by playwright, against the app
served by uvicorn on a loopback port. It signs in with a viewer key, finds the heatmap and the stage
rows, watches live progress arrive without a reload, and keeps screenshots under test-artifacts/."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn
from sqlalchemy import select

from service.registry.models import Stage, utcnow
from service.registry.session import session_scope
from tests.conftest import require
from tests.test_dashboard_support import ACT_CALLS, SUCCESS, artifacts_dir, taught  # noqa: F401
from tests.test_service_support import Api

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def base_url(taught: Api) -> Iterator[str]:  # noqa: F811
    """The taught app under uvicorn on 127.0.0.1 (lifespan already run by the test client)."""
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(taught.app, host="127.0.0.1", port=port, log_level="warning", lifespan="off")
    )
    thread = threading.Thread(target=server.run, name="uvicorn-dashboard", daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture
def browser_page(tmp_path: Path) -> Iterator[object]:
    require(CHROMIUM.exists(), f"{CHROMIUM} is missing: apt-get install -y chromium")
    playwright_api = pytest.importorskip("playwright.sync_api")
    with playwright_api.sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path / "profile"),
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 900},
        )
        try:
            yield context.pages[0] if context.pages else context.new_page()
        finally:
            context.close()
    shutil.rmtree(tmp_path / "profile", ignore_errors=True)


def _set_progress(api: Api, index: int, step: int, total: int) -> None:
    with session_scope(api.settings.database_url) as session:
        stage = session.scalars(select(Stage).where(Stage.index == index)).one()
        stage.status, stage.started_at = "running", utcnow()
        stage.progress = {"phase": "adapters", "step": step, "total": total, "loss": 0.5, "eta_s": 12.0}


def test_a_person_signs_in_and_reads_the_policy_page(taught: Api, base_url: str, browser_page) -> None:  # noqa: F811
    page = browser_page
    requested: list[str] = []
    problems: list[str] = []
    page.on("request", lambda request: requested.append(request.url))
    page.on("console", lambda message: message.type == "error" and problems.append(message.text))
    page.on("pageerror", lambda error: problems.append(str(error)))

    # Without a key: the sign-in form. A wrong key is refused there; the viewer key gets in.
    response = page.goto(f"{base_url}/dashboard")
    assert response is not None and response.status == 401
    page.fill("input[name=key]", "clare_not-a-key")
    page.click("form.login button")
    assert "unknown or revoked" in page.inner_text("#message")
    page.fill("input[name=key]", taught.keys["viewer"])
    page.click("form.login button")
    page.wait_for_selector("table#policies")
    problems.clear()  # the two refusals above were logged as failed loads (401), as they should be
    assert page.url == f"{base_url}/dashboard"
    rows = page.locator("tr.policy-row")
    assert sorted(rows.evaluate_all("rows => rows.map(r => r.dataset.policy)")) == ["arm", "idle"]
    page.screenshot(path=str(artifacts_dir() / "dashboard-index.png"), full_page=True)

    page.click("a[href='/dashboard/policies/arm']")
    page.wait_for_selector("svg#success-heatmap")
    assert page.inner_text("#policy-name") == "arm"
    assert "learns <two> tasks & keeps them" in page.inner_text("main")

    # The heatmap: one coloured cell per evaluation, at its (task, stage), with its value written in.
    cells = page.locator("svg#success-heatmap g.cell:not(.empty)")
    assert cells.count() == len(SUCCESS)
    found = {
        (int(c["task"]), int(c["stage"])): float(c["success"])
        for c in cells.evaluate_all("cells => cells.map(c => ({...c.dataset}))")
    }
    assert found == pytest.approx(SUCCESS)
    assert page.locator("svg#success-heatmap").bounding_box()["width"] > 200
    assert page.inner_text("#kpi-nbt .v") == "20.0%"

    # The stage rows: two learned, the third still queued.
    statuses = page.locator("tr.stage-row").evaluate_all(
        "rows => rows.map(r => [r.dataset.stage, r.dataset.status])"
    )
    assert statuses == [["1", "ready"], ["2", "ready"], ["3", "queued"]]
    assert page.locator("svg#parameters-chart g.bar").count() == 2
    assert page.locator("svg#links-chart g.link").count() > 0
    assert page.locator("tr.act-call").count() == ACT_CALLS
    page.screenshot(path=str(artifacts_dir() / "dashboard-policy.png"), full_page=True)

    # Live progress: the page follows the running stage without reloading.
    page.evaluate("() => { window.sameDocument = true; }")
    _set_progress(taught, 3, 30, 120)
    page.wait_for_selector("tr.stage-row[data-stage='3'][data-status='running']", timeout=15_000)
    row = page.locator("tr.stage-row[data-stage='3']")
    assert row.locator("[data-field=bar]").evaluate("bar => bar.value") == pytest.approx(0.25)
    assert row.locator("[data-field=status]").inner_text() == "running"
    assert row.locator("[data-field=steps]").inner_text() == "30/120"
    assert row.locator("[data-field=eta]").inner_text() == "12.0 s"
    assert row.locator("[data-field=duration]").inner_text().endswith(" s")  # running for a while now
    assert page.evaluate("() => window.sameDocument") is True  # updated in place, not reloaded
    page.screenshot(path=str(artifacts_dir() / "dashboard-live.png"), full_page=True)

    # Cancelling through the API ends the stage; the page notices and shows it.
    cancelled = taught.request("POST", "/v1/policies/arm/stages/3/cancel", role="operator")
    assert cancelled.status_code == 200
    page.wait_for_selector("tr.stage-row[data-stage='3'][data-status='cancelled']", timeout=15_000)

    # Nothing came from anywhere but the service itself, and the page ran without script errors.
    assert requested and all(url.startswith(base_url) for url in requested), requested
    assert problems == []


def test_a_key_in_the_link_becomes_a_cookie_and_leaves_the_address_bar(
    taught: Api,  # noqa: F811
    base_url: str,
    browser_page,
) -> None:
    page = browser_page
    page.goto(f"{base_url}/dashboard/policies/arm?key={taught.keys['viewer']}")
    page.wait_for_selector("svg#success-heatmap")
    assert page.url == f"{base_url}/dashboard/policies/arm"
    cookie = next(c for c in page.context.cookies() if c["name"] == "clare_dashboard_session")
    assert cookie["value"] != taught.keys["viewer"]  # a session token, never the key
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["path"] == "/dashboard"
    assert page.evaluate("document.cookie") == ""  # not readable by scripts
    page.click("header.top form button")  # sign out
    page.wait_for_selector("form.login")
    assert page.goto(f"{base_url}/dashboard/policies/arm").status == 401
