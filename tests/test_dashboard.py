"""The dashboard over HTTP (no browser): pages say what the registry and the act traffic hold, the
numbers are clare.bench.metrics', input is escaped, nothing is loaded from elsewhere, and only keys
that may read get in (by header, ?key= turned cookie, or the sign-in form)."""

from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clare.bench.metrics import compute
from clare_client import msgpack_numpy
from clare_client.models import Timing
from service.app import create_app
from service.core.config import Settings
from service.dashboard.access import COOKIE, safe_next
from service.dashboard.charts import colour, count, heatmap, links
from service.dashboard.continual_metrics import continual_metrics, format_nbt
from service.dashboard.view import LinkView, SuccessMatrix
from service.registry.models import Stage
from service.registry.session import session_scope
from service.serving.act import ActResult
from service.serving.batching import Prediction
from service.serving.traffic import ActTraffic
from tests.test_dashboard_support import ACT_CALLS, SUCCESS, taught  # noqa: F401
from tests.test_service_support import Api
from tests.test_worker_support import submit_stage, upload_task

PAGE = "/dashboard/policies/arm"


def _result(
    policy: str,
    version: int,
    total_ms: float,
    novelty: float | None,
    adapter: int | None,
    media_type: str = "application/json",
) -> ActResult:
    routing = {"proj_state": {"discriminator": 0, "adapter": adapter, "errors": [0.1]}}
    prediction = Prediction(version, np.zeros((2, 2), np.float32), routing, novelty, total_ms / 2)
    return ActResult(policy, media_type, prediction, Timing(0.1, total_ms / 2, total_ms))


def test_act_traffic_keeps_the_newest_calls_of_each_policy_within_its_capacity() -> None:
    traffic = ActTraffic(capacity=3)
    for i in range(5):
        traffic.record(
            "a", _result("a", i, total_ms=10.0 * (i + 1), novelty=float(i), adapter=i % 2).call(at=i)
        )
    traffic.record(
        "b",
        _result("b", 7, total_ms=1.0, novelty=None, adapter=None, media_type="application/msgpack").call(),
    )
    recent = traffic.recent("a")
    assert [c.version for c in recent] == [4, 3, 2]  # newest first, the two oldest dropped
    assert traffic.recent("a", limit=1)[0].adapters == {"proj_state": 0}
    summary = traffic.summary("a")
    assert summary.count == 3
    assert (summary.latency_p50_ms, summary.latency_p95_ms) == (40.0, 50.0)
    assert summary.novelty_mean == pytest.approx(3.0)
    assert summary.adapter_use == {"proj_state": {0: 2, 1: 1}}
    other = traffic.summary("b")
    assert other.count == 1 and other.novelty_mean is None and other.calls[0].encoding == "msgpack"
    assert other.adapter_use == {"proj_state": {None: 1}}
    assert traffic.summary("nobody").count == 0 and traffic.summary("nobody").latency_p50_ms is None
    with pytest.raises(ValueError, match="capacity"):
        ActTraffic(capacity=0)


def test_act_traffic_records_from_many_threads_without_losing_or_exceeding() -> None:
    traffic = ActTraffic(capacity=500)

    def hammer(offset: int) -> None:
        for i in range(100):
            traffic.record("a", _result("a", offset + i, 1.0, 0.0, 0).call())

    threads = [threading.Thread(target=hammer, args=(k * 1000,)) for k in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(traffic.recent("a")) == 500
    assert len({c.version for c in traffic.recent("a")}) == 500


def test_metrics_cover_the_largest_fully_evaluated_prefix_of_the_matrix() -> None:
    cells = {(1, 1): (0.9, 10), (1, 2): (0.5, 10), (2, 2): (1.0, 10), (1, 3): (0.4, 10), (3, 3): (0.7, 10)}
    matrix = SuccessMatrix(size=3, tasks={1: "a", 2: "b", 3: "c"}, cells=cells)
    assert matrix.complete_prefix() == 2  # r[2][3] is missing
    metrics, stages = matrix.metrics()
    expected = compute([[0.9, 0.5], [None, 1.0]])
    assert stages == 2
    assert (metrics.auc, metrics.fwt, metrics.nbt) == (expected.auc, expected.fwt, expected.nbt)
    full = SuccessMatrix(size=3, tasks={}, cells={**cells, (2, 3): (0.8, 10)})
    assert full.metrics() == (continual_metrics([[0.9, 0.5, 0.4], [None, 1.0, 0.8], [None, None, 0.7]]), 3)
    assert SuccessMatrix(size=2, tasks={}, cells={(2, 2): (1.0, 5)}).metrics() is None


def test_nbt_of_a_single_stage_is_undefined_not_zero() -> None:
    one = SuccessMatrix(size=1, tasks={1: "a"}, cells={(1, 1): (0.9, 10)}).metrics()
    assert one is not None and one[0].nbt is None and one[0].auc == 0.9
    assert continual_metrics([[0.9]]).to_dict() == {"auc": 0.9, "fwt": 0.9, "nbt": None}
    assert format_nbt(None) == "undefined (one stage)"


def test_charts_colour_scale_numbers_and_escaped_labels() -> None:
    assert colour(0.0) == "#440154" and colour(1.0) == "#fde725" and colour(2.0) == colour(1.0)
    assert colour(0.5) == "#21918c"
    assert (count(950), count(13_000), count(2_500_000)) == ("950", "13.0k", "2.5M")
    svg = str(heatmap(SuccessMatrix(size=1, tasks={1: "<img src=x>"}, cells={(1, 1): (0.5, 4)})))
    assert "<img" not in svg and "&lt;img src=x&gt;" in svg and 'data-success="0.5000"' in svg
    drawn = str(links(["<l>"], [], [LinkView("<l>", 1, 0, False, 0.1, 0.01)]))
    assert "<l>" not in drawn and 'data-layer="&lt;l&gt;"' in drawn


def _cells(html: str) -> dict[tuple[int, int], float]:
    found = re.findall(r'<g class="cell" data-task="(\d+)" data-stage="(\d+)" data-success="([\d.]+)"', html)
    return {(int(n), int(m)): float(v) for n, m, v in found}


def test_the_policy_page_shows_what_the_registry_holds(taught: Api) -> None:  # noqa: F811
    api = taught
    response = api.request("GET", PAGE, role="viewer")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/html")
    html = response.text

    evaluations = api.request("GET", "/v1/policies/arm/evaluations", role="viewer").json()
    assert _cells(html) == pytest.approx(
        {(e["task_index"], e["stage_index"]): e["success_rate"] for e in evaluations}
    )
    expected = compute([[SUCCESS[(1, 1)], SUCCESS[(1, 2)]], [None, SUCCESS[(2, 2)]]])
    for name, value in (("auc", expected.auc), ("fwt", expected.fwt), ("nbt", expected.nbt)):
        assert re.search(rf'id="kpi-{name}"><div class="v">{value * 100:.1f}%<', html), name

    stages = api.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").json()
    rows = re.findall(r'<tr class="stage-row" data-stage="(\d+)" data-status="(\w+)">', html)
    assert (
        rows
        == [(str(s["index"]), s["status"]) for s in stages]
        == [("1", "ready"), ("2", "ready"), ("3", "queued")]
    )

    for stage in stages[:2]:  # the duration cell breaks the time down by phase
        row = html.split(f'data-stage="{stage["index"]}" data-status="ready">')[1].split("</tr>")[0]
        phases = re.search(r'data-field="duration" title="([^"]+)"', row).group(1)
        assert "adapters" in phases and "discriminators" in phases and "attempt" not in phases

    # Per stage, per layer: the decision and the z-scores the worker recorded.
    for stage in stages[:2]:
        block = html.split(f'<details class="stage-decisions" data-stage="{stage["index"]}"')[1].split(
            "</details>"
        )[0]
        for layer in stage["record"]["layers"]:
            row = block.split(
                f'data-layer="{layer["name"]}" data-expanded="{str(layer["expanded"]).lower()}"'
            )[1]
            row = row.split("</tr>")[0]
            assert re.findall(r'class="num z \w+">(-?[\d.]+)<', row) == [
                f"{z:.2f}" for z in layer["z_scores"]
            ]
            label = (
                f"new adapter A{layer['adapter']}"
                if layer["expanded"]
                else f"auxiliary → A{layer['adapter']}"
            )
            assert label in row

    # Links drawn = the discriminators the registry lists; adapters drawn = its adapters.
    discriminators = api.request("GET", "/v1/policies/arm/discriminators", role="viewer").json()
    drawn = re.findall(
        r'<g class="link" data-layer="([^"]+)" data-stage="(\d+)" '
        r'data-adapter="(\d+)" data-auxiliary="(\w+)">',
        html,
    )
    assert sorted(drawn) == sorted(
        (d["layer"], str(d["stage"]), str(d["adapter_index"]), str(d["auxiliary"]).lower())
        for d in discriminators
    )
    adapters = api.request("GET", "/v1/policies/arm/adapters", role="viewer").json()
    assert sorted(re.findall(r'<g class="adapter" data-layer="([^"]+)" data-index="(\d+)">', html)) == sorted(
        (a["layer"], str(a["index"])) for a in adapters
    )
    bars = re.findall(r'<g class="bar" data-stage="(\d+)">', html)
    assert bars == ["1", "2"]
    total = sum(s["record"]["parameters_added"] for s in stages[:2])
    assert f"{total:,} added in all so far" in html

    assert html.count('<tr class="act-call">') == ACT_CALLS
    assert f'id="traffic-count">{ACT_CALLS}<' in html


def test_pages_escape_input_and_load_nothing_from_elsewhere(taught: Api) -> None:  # noqa: F811
    response = taught.request("GET", PAGE, role="viewer")
    html = response.text
    assert "learns &lt;two&gt; tasks &amp; keeps them" in html and "<two>" not in html
    policy = response.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "connect-src 'self'" in policy
    nonce = re.search(r"script-src 'nonce-([^']+)'", policy).group(1)
    assert re.findall(r"<script( [^>]*)?>", html) == [f' nonce="{nonce}"']
    assert re.findall(r"<style( [^>]*)?>", html) == [f' nonce="{nonce}"']
    assert not re.search(r'(src|href)="(https?:)?//', html)  # no CDN, no other host
    assert " style=" not in html  # inline style attributes would break the CSP
    assert response.headers["cache-control"] == "no-store"


def test_the_index_lists_every_policy_with_its_state(taught: Api) -> None:  # noqa: F811
    html = taught.request("GET", "/dashboard", role="viewer").text
    names = re.findall(r'<tr class="policy-row" data-policy="([^"]+)">', html)
    assert names == sorted(names) and {"arm", "idle"} <= set(names)
    arm = html.split('data-policy="arm"')[1].split("</tr>")[0]
    assert (
        "stage 3 queued" in arm
        and "2 / 3" in arm
        and f'<td class="num" data-field="calls">{ACT_CALLS}</td>' in arm
    )
    auc = compute([[SUCCESS[(1, 1)], SUCCESS[(1, 2)]], [None, SUCCESS[(2, 2)]]]).auc
    assert f'data-field="auc">{auc * 100:.1f}% <span class="muted small">(1..2)' in arm
    assert '<meta http-equiv="refresh" content="10">' in html  # a stage is pending: the list follows it
    idle = html.split('data-policy="idle"')[1].split("</tr>")[0]
    assert "idle" in idle and "0 / 0" in idle and 'data-field="auc">–<' in idle


def test_the_live_endpoint_reports_stage_progress_and_traffic(taught: Api) -> None:  # noqa: F811
    live = taught.request("GET", f"{PAGE}/live", role="viewer").json()
    assert live["policy"] == "arm" and live["version"] == 2 and live["pending"] is True
    assert [(s["index"], s["status"], s["fraction"]) for s in live["stages"]] == [
        (1, "ready", 1.0),
        (2, "ready", 1.0),
        (3, "queued", 0.0),
    ]
    assert all(s["duration_s"] > 0 for s in live["stages"][:2]) and live["stages"][2]["duration_s"] is None
    assert live["traffic"]["count"] == ACT_CALLS and live["traffic"]["latency_p50_ms"] > 0
    missing = taught.request("GET", "/dashboard/policies/nope/live", role="viewer")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "unknown_policy"
    page = taught.request("GET", "/dashboard/policies/nope", role="viewer")
    assert (
        page.status_code == 404
        and "no policy named" in page.text
        and "text/html" in page.headers["content-type"]
    )


def test_act_calls_appear_in_the_traffic_of_their_policy(taught: Api) -> None:  # noqa: F811
    state = [0.1, -0.2, 0.3, 0.0]
    json_call = {"observation": {"observation.state": state}, "task": "push", "seed": 1}
    assert taught.request("POST", "/v1/policies/idle/act", role="robot", json=json_call).status_code == 200
    packed = msgpack_numpy.packb(
        {**json_call, "observation": {"observation.state": np.asarray(state, np.float32)}}
    )
    response = taught.request(
        "POST",
        "/v1/policies/idle/act",
        role="robot",
        content=packed,
        headers={"Content-Type": "application/msgpack"},
    )
    assert response.status_code == 200
    traffic = taught.app.state.services.traffic.recent("idle")
    assert [(c.version, c.encoding) for c in traffic] == [(0, "msgpack"), (0, "json")]
    assert all(c.novelty is None and set(c.adapters.values()) == {None} for c in traffic)
    html = taught.request("GET", "/dashboard/policies/idle", role="viewer").text
    assert (
        html.count('<tr class="act-call">') == 2 and "No stages yet" in html and "No evaluations yet" in html
    )
    assert (
        len(taught.app.state.services.traffic.recent("arm")) == ACT_CALLS
    )  # another policy's calls stay apart


@pytest.fixture
def browser(taught: Api) -> Iterator[TestClient]:  # noqa: F811
    """A client with its own cookie jar, like a fresh browser."""
    yield TestClient(taught.app, base_url="http://localhost")


def test_signing_in_needs_a_key_that_may_read(taught: Api, browser: TestClient) -> None:  # noqa: F811
    first = browser.get(PAGE)
    assert first.status_code == 401 and 'action="/dashboard/login"' in first.text
    assert f'name="next" value="{PAGE}"' in first.text
    assert browser.get(f"{PAGE}/live").json()["error"]["code"] == "missing_key"
    robot = browser.get(PAGE, headers={"Authorization": f"Bearer {taught.keys['robot']}"})
    assert robot.status_code == 403 and "robot key may not read" in robot.text
    for role in ("viewer", "operator", "admin"):
        assert browser.get(PAGE, headers={"Authorization": f"Bearer {taught.keys[role]}"}).status_code == 200
    wrong = browser.post("/dashboard/login", data={"key": "clare_nope", "next": PAGE})
    assert wrong.status_code == 401 and "unknown or revoked" in wrong.text
    refused = browser.post("/dashboard/login", data={"key": taught.keys["robot"], "next": PAGE})
    assert refused.status_code == 403 and COOKIE not in refused.cookies

    signed = browser.post(
        "/dashboard/login", data={"key": taught.keys["viewer"], "next": PAGE}, follow_redirects=False
    )
    assert signed.status_code == 303 and signed.headers["location"] == PAGE
    cookie = signed.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/dashboard" in cookie
    assert browser.get(PAGE).status_code == 200 and browser.get(f"{PAGE}/live").status_code == 200
    token = browser.cookies[COOKIE]
    assert taught.keys["viewer"] not in cookie and token not in taught.keys.values()
    out = browser.post("/dashboard/logout", follow_redirects=False)
    assert out.status_code == 303 and f'{COOKIE}=""' in out.headers["set-cookie"]
    browser.cookies.clear()
    assert browser.get(PAGE).status_code == 401
    # Signing out ended the session on the server: the old cookie no longer opens the page.
    browser.cookies.set(COOKIE, token, path="/dashboard")
    assert browser.get(PAGE).status_code == 401


def test_revoking_a_key_ends_its_dashboard_sessions(taught: Api, browser: TestClient) -> None:  # noqa: F811
    from clare_client.protocol import Role as KeyRole
    from service.registry import keys
    from service.registry.keys import create_api_key

    with session_scope(taught.settings.database_url) as session:
        row, key = create_api_key(session, KeyRole.viewer, "temporary")
        session.commit()
        key_id = row.id
    browser.post("/dashboard/login", data={"key": key, "next": PAGE})
    assert browser.get(PAGE).status_code == 200
    with session_scope(taught.settings.database_url) as session:
        keys.revoke(session, key_id)
        session.commit()
    assert browser.get(PAGE).status_code == 401


def test_a_key_in_the_link_is_moved_into_a_cookie(taught: Api, browser: TestClient) -> None:  # noqa: F811
    response = browser.get(f"{PAGE}?key={taught.keys['viewer']}&tab=x", follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == f"{PAGE}?tab=x"
    assert taught.keys["viewer"] not in response.headers["set-cookie"]  # a session token, not the key
    assert browser.get(f"{PAGE}?tab=x").status_code == 200
    # A revoked or unknown key in the cookie is refused, and the cookie is cleared.
    browser.cookies.clear()
    browser.cookies.set(COOKIE, "clare_gone", path="/dashboard")
    stale = browser.get(PAGE)
    assert stale.status_code == 401 and f'{COOKIE}=""' in stale.headers["set-cookie"]
    assert browser.get(f"{PAGE}?key=clare_nope").status_code == 401


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("/dashboard/policies/arm", "/dashboard/policies/arm"),
        ("https://evil.example/dashboard", "/dashboard"),
        ("//evil.example/dashboard", "/dashboard"),
        ("/v1/keys", "/dashboard"),
        ("", "/dashboard"),
    ],
)
def test_redirects_after_sign_in_stay_on_the_dashboard(target: str, expected: str) -> None:
    assert safe_next(target) == expected


def test_in_development_mode_the_dashboard_is_open(settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"dev_no_auth": True}))
    with TestClient(app, base_url="http://localhost") as client:
        response = client.get("/dashboard")
        assert response.status_code == 200 and "development mode: no authentication" in response.text
        assert "No policies yet" in response.text


def test_a_failed_stage_shows_its_error_escaped(taught: Api, tmp_path: Path) -> None:  # noqa: F811
    taught.create_policy("broken")
    stage = submit_stage(taught, "broken", upload_task(taught, "broken", "task x", 5, tmp_path))
    with session_scope(taught.settings.database_url) as session:
        row = session.get(Stage, stage["id"])
        row.status, row.error = "failed", "ValueError: <bad> input"
        row.progress = {"phase": "failed", "step": 0, "total": 0, "loss": None, "eta_s": None}
    html = taught.request("GET", "/dashboard/policies/broken", role="viewer").text
    assert '<tr class="stage-row" data-stage="1" data-status="failed">' in html
    error = html.split('<tr class="stage-error" data-stage="1">')[1].split("</tr>")[0]
    assert "ValueError: &lt;bad&gt; input" in error
    live = taught.request("GET", "/dashboard/policies/broken/live", role="viewer").json()
    assert live["pending"] is False and live["stages"][0]["error"] == "ValueError: <bad> input"
