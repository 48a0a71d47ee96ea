"""The dashboard's labels say what the numbers are: the bounded novelty score and its threshold, the
real count of act calls beside the capped statistics, discriminators counted from 0 as the API counts
them, stage warnings on their stage, and what the sign-in cookie really holds."""

from __future__ import annotations

import copy
import re
from collections.abc import Iterator

import numpy as np
import pytest

from clare.continual.novelty import NOVELTY_THRESHOLD
from clare_client.models import Timing
from service.registry.models import Policy, Stage
from service.registry.session import session_scope
from service.registry.stages import summarize
from service.serving.act import ActResult
from service.serving.batching import Prediction
from service.serving.traffic import ActTraffic
from tests.test_dashboard_support import taught  # noqa: F401
from tests.test_service_support import Api

PAGE = "/dashboard/policies/arm"
NOVELTIES = [0.1, 0.7, 0.2, 0.9, 0.55]  # oldest first; 0.7, 0.9 and 0.55 are from the threshold on


def _result(novelty: float | None) -> ActResult:
    routing = {"proj_state": {"discriminator": 0, "adapter": 0, "errors": [0.1]}}
    prediction = Prediction(2, np.zeros((2, 2), np.float32), routing, novelty, 1.0)
    return ActResult("arm", "application/json", prediction, Timing(0.1, 1.0, 2.0))


@pytest.fixture
def small_traffic(taught: Api) -> Iterator[ActTraffic]:  # noqa: F811
    """The app's traffic replaced by one that keeps 3 calls per policy, holding NOVELTIES."""
    services = taught.app.state.services
    kept, services.traffic = services.traffic, ActTraffic(capacity=3)
    for i, novelty in enumerate(NOVELTIES):
        services.traffic.record("arm", _result(novelty).call(at=float(i)))
    yield services.traffic
    services.traffic = kept


def test_the_act_reply_and_the_traffic_agree_on_which_calls_were_novel() -> None:
    for novelty, novel in ((0.49, False), (NOVELTY_THRESHOLD, True), (0.9, True), (None, None)):
        result = _result(novelty)
        assert result.call().novel is novel and result.novelty()["novel"] is novel
    traffic = ActTraffic(capacity=3)
    for novelty in NOVELTIES:
        traffic.record("arm", _result(novelty).call())
    summary = traffic.summary("arm")
    # 5 answered, 3 kept (0.2, 0.9, 0.55): two of the kept ones are flagged.
    assert (summary.total, summary.count, summary.capacity) == (5, 3, 3)
    assert (summary.novel_count, summary.scored_count) == (2, 3)
    assert traffic.total("arm") == 5 and traffic.total("nobody") == 0


def test_the_traffic_card_names_the_bounded_score_its_threshold_and_the_real_count(
    taught: Api,  # noqa: F811
    small_traffic: ActTraffic,
) -> None:
    html = taught.request("GET", PAGE, role="viewer").text
    traffic = html.split('<section class="card" id="traffic">')[1].split("</section>")[0]
    assert "min z-score" not in traffic
    assert "mean novelty score (0 familiar … 1 unfamiliar)" in traffic
    assert 'id="traffic-total">5<' in traffic and 'id="traffic-count">3<' in traffic
    assert "5 calls answered" in traffic and "at most 3 are kept" in traffic
    assert 'id="traffic-novel">2 / 3<' in traffic and f"score ≥ {NOVELTY_THRESHOLD}" in traffic
    # The novelty chart: drawn on 0..1 with the threshold line, the flagged calls marked.
    spark = traffic.split('<svg id="novelty-spark"')[1].split("</svg>")[0]
    line = re.search(r'<line class="threshold" data-threshold="([\d.]+)" x1="0" y1="([\d.]+)"', spark)
    assert line is not None and float(line.group(1)) == NOVELTY_THRESHOLD
    assert float(line.group(2)) == pytest.approx(4 + 40 * (1 - NOVELTY_THRESHOLD))  # half-way up
    assert spark.count('class="flagged"') == 2
    rows = re.findall(r'<td data-field="novel">(.*?)</td>', traffic)
    assert rows == ['<span class="badge novel">novel</span>', '<span class="badge novel">novel</span>', "no"]
    live = taught.request("GET", f"{PAGE}/live", role="viewer").json()["traffic"]
    assert (live["total"], live["count"], live["novel_count"], live["scored_count"]) == (5, 3, 2, 3)

    index = taught.request("GET", "/dashboard", role="viewer").text
    arm = index.split('data-policy="arm"')[1].split("</tr>")[0]
    assert '<td class="num" data-field="calls">5</td>' in arm  # the real count, not the 3 kept
    assert "keep the newest 3 of each policy" in index and "Recent act calls" not in index


def test_discriminators_are_numbered_from_0_as_the_api_numbers_them(taught: Api) -> None:  # noqa: F811
    html = taught.request("GET", PAGE, role="viewer").text
    stages = taught.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").json()
    numbers = {layer["discriminator"] for s in stages[:2] for layer in s["record"]["layers"]}
    assert numbers == {0, 1}
    drawn = re.findall(r'<g class="link" data-layer="[^"]+" data-stage="(\d+)"[^>]*>.*?>D(\d+)</text>', html)
    assert drawn and all(int(d) == int(stage) - 1 for stage, d in drawn)
    assert {int(d) for _, d in drawn} == numbers
    # Stage 2's table scores the one earlier discriminator, the API's discriminator 0.
    block = html.split('<details class="stage-decisions" data-stage="2"')[1].split("</details>")[0]
    assert re.findall(r'<th class="num">z vs D(\d+)</th>', block) == ["0"]
    chips = html.split('<table id="adapter-table">')[1].split("</table>")[0]
    assert set(re.findall(r">D(\d+)", chips)) == {"0", "1"}


def test_stage_warnings_show_on_their_stage_row(taught: Api) -> None:  # noqa: F811
    warning = {
        "kind": "input_out_of_range",
        "message": "state dimension 11 reaches 998 pre-training standard deviations <from> the base's mean",
        "dimension": 11,
        "value": 998.0,
    }
    with session_scope(taught.settings.database_url) as session:
        policy = session.query(Policy).filter_by(name="arm").one()
        stage = session.query(Stage).filter_by(policy_id=policy.id, index=2).one()
        before = copy.deepcopy(stage.record)
        stage.record = {**before, "warnings": [warning]}
        stage.summary = summarize(stage.record)  # what the registry writes beside a record
    try:
        api_record = taught.request("GET", "/v1/policies/arm/stages/2", role="viewer").json()["record"]
        assert api_record["warnings"][0]["kind"] == "input_out_of_range"
        html = taught.request("GET", PAGE, role="viewer").text
        assert '<tr class="stage-warnings" data-stage="1">' not in html
        row = html.split('<tr class="stage-warnings" data-stage="2">')[1].split("</tr>")[0]
        assert '<li data-kind="input_out_of_range"><strong>input_out_of_range</strong>:' in row
        assert "998 pre-training standard deviations &lt;from&gt; the base" in row
        stage_row = html.split('<tr class="stage-row" data-stage="2"')[1].split("</tr>")[0]
        assert "⚠ 1" in stage_row
    finally:
        with session_scope(taught.settings.database_url) as session:
            policy = session.query(Policy).filter_by(name="arm").one()
            stage = session.query(Stage).filter_by(policy_id=policy.id, index=2).one()
            stage.record, stage.summary = before, summarize(before)


def test_the_sign_in_page_says_the_cookie_holds_a_session_not_the_key(taught: Api) -> None:  # noqa: F811
    from fastapi.testclient import TestClient

    html = TestClient(taught.app, base_url="http://localhost").get(PAGE).text
    assert "kept in a cookie" not in html
    assert "The key itself is not stored in this browser" in html
    assert "random token" in html and "revoked" in html and "12 hours" in html
