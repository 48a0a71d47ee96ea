"""The client's HTTP wrappers against canned answers: every answer is read into its dataclass (nested
records, times, maps), fields a newer server adds are ignored, lists follow the next-page cursor
(the stage list with or without its records), waiting ends on the stage's final status, and failures
become ClientErrors with a code."""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import UTC, datetime

import httpx
import numpy as np
import pytest

from clare_client import ClareClient, ClientError, StageFailedError, msgpack_numpy
from clare_client.models import (
    LayerRouting,
    Progress,
    RecordSummary,
    Stage,
    StageRecord,
    StageSummary,
    Timing,
)
from clare_client.protocol import MSGPACK, NEXT_CURSOR

LAYER = {
    "name": "proj_cond",
    "z_scores": [3.5],
    "mean_errors": [0.2],
    "expanded": True,
    "reason": "every z above gamma",
    "adapter": 1,
    "discriminator": 1,
    "links": [0, 1],
    "adapter_parameters": 100,
    "discriminator_parameters": 50,
    "discriminator_loss": 0.01,
    "error_mean": 0.1,
    "error_std": 0.02,
    "some_future_field": "ignored",
}
STAGE = {
    "id": 7,
    "index": 1,
    "status": "ready",
    "progress": {"phase": "ready", "step": 1, "total": 1, "loss": 0.3, "eta_s": 0.0},
    "hyperparameters": {"adapter_steps": 5},
    "config": {"gamma": 2.5, "adapter_steps": 5},
    "dataset_id": 3,
    "record": {"stage": 1, "tasks": ["push"], "num_frames": 40, "layers": [LAYER], "adapter_loss": 0.3},
    "error": None,
    "timings": {"adapters": 1.5},
    "artifact_key": "ab" * 32,
    "created_at": "2026-12-12T06:00:00Z",
    "started_at": "2026-12-12T06:00:02Z",
    "finished_at": None,
}
POLICY = {
    "id": 1,
    "name": "arm",
    "description": "",
    "feature_schema": {"state_dim": 4, "action_dim": 2, "cameras": {}},
    "policy_config": {},
    "base_artifact": "cd" * 32,
    "current_version": 1,
    "created_at": "2026-12-12T06:00:00Z",
}


def _client(answer: Callable[[httpx.Request], httpx.Response]) -> ClareClient:
    return ClareClient("http://robot-server", "k", transport=httpx.MockTransport(answer))


def test_network_failures_become_client_errors() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    def slow(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("timed out", request=request)

    with pytest.raises(ClientError) as refused:
        _client(refuse).health()
    assert refused.value.code == "connection_error" and refused.value.status is None
    with pytest.raises(ClientError) as timed_out:
        _client(slow).health()
    assert timed_out.value.code == "timeout"

    def not_json(request: httpx.Request) -> httpx.Response:
        assert request.headers["authorization"] == "Bearer k"
        return httpx.Response(502, text="bad gateway")

    with pytest.raises(ClientError) as gateway:
        _client(not_json).health()
    assert (gateway.value.status, gateway.value.code) == (502, "http_error")

    def refusal(request: httpx.Request) -> httpx.Response:
        return httpx.Response(404, json={"error": {"code": "unknown_policy", "message": "no policy 'x'"}})

    with pytest.raises(ClientError) as unknown:
        _client(refusal).get_policy("x")
    assert (unknown.value.status, unknown.value.code, unknown.value.message) == (
        404,
        "unknown_policy",
        "no policy 'x'",
    )


def test_answers_are_read_into_their_dataclasses() -> None:
    stage = _client(lambda request: httpx.Response(200, json=STAGE)).get_stage("arm", 1)
    assert isinstance(stage, Stage) and isinstance(stage.progress, Progress)
    assert isinstance(stage.record, StageRecord) and stage.record.layers[0].z_scores == [3.5]
    assert not hasattr(stage.record.layers[0], "some_future_field")
    assert stage.created_at == datetime(2026, 12, 12, 6, 0, tzinfo=UTC) and stage.finished_at is None
    assert stage.progress.loss == 0.3 and stage.config == {"gamma": 2.5, "adapter_steps": 5}
    queued = _client(lambda request: httpx.Response(200, json={**STAGE, "record": None})).get_stage("arm", 1)
    assert queued.record is None


def test_lists_follow_the_next_page_cursor() -> None:
    asked: list[str | None] = []

    def pages(request: httpx.Request) -> httpx.Response:
        cursor = request.url.params.get("cursor")
        asked.append(cursor)
        if cursor is None:
            return httpx.Response(200, json=[POLICY], headers={NEXT_CURSOR: "page2"})
        return httpx.Response(200, json=[{**POLICY, "id": 2, "name": "arm-2"}])

    assert [p.name for p in _client(pages).list_policies()] == ["arm", "arm-2"]
    assert asked == [None, "page2"]


SUMMARY = {
    "tasks": ["push"],
    "adapters_added": 1,
    "warnings": [
        {"kind": "error_spread", "message": "spread", "layer": "proj_cond", "dimension": None, "value": None}
    ],
    "adapter_parameters": 100,
    "discriminator_parameters": 50,
    "layers": [
        {
            "name": "proj_cond",
            "expanded": True,
            "adapter": 1,
            "reason": "r",
            "earlier": 2,
            "lowest": [[2, 0.5]],
        }
    ],
}


def test_stage_lists_read_summaries_and_records_only_when_asked() -> None:
    asked: list[dict[str, str]] = []
    listed = {key: value for key, value in STAGE.items() if key != "record"}

    def pages(request: httpx.Request) -> httpx.Response:
        asked.append(dict(request.url.params))
        wanted = request.url.params.get("include") == "record"
        row = {**listed, "summary": SUMMARY, **({"record": STAGE["record"]} if wanted else {})}
        if "cursor" not in request.url.params:
            return httpx.Response(200, json=[row], headers={NEXT_CURSOR: "page2"})
        return httpx.Response(200, json=[{**row, "id": 8, "index": 2, "summary": None}])

    first, second = _client(pages).list_stages("arm")
    assert isinstance(first, StageSummary) and first.record is None and second.summary is None
    assert isinstance(first.summary, RecordSummary) and first.summary.layers[0].lowest == [(2, 0.5)]
    assert first.summary.warnings[0].kind == "error_spread" and first.summary.warnings[0].value is None
    assert asked == [{}, {"cursor": "page2"}]

    asked.clear()
    with_records = _client(pages).list_stages("arm", records=True)
    assert all(isinstance(stage.record, StageRecord) for stage in with_records)
    assert asked == [{"include": "record"}, {"include": "record", "cursor": "page2"}]


def _act_answer(request: httpx.Request) -> httpx.Response:
    body = (
        msgpack_numpy.unpackb(request.content)
        if request.headers["content-type"] == MSGPACK
        else json.loads(request.content)
    )
    state = np.asarray(body["observation"]["observation.state"], dtype=np.float32)
    reply = {
        "policy": "arm",
        "model_version": 2,
        "actions": np.repeat(state[None, :2], 3, axis=0),
        "routing": {"proj_cond": {"discriminator": 1, "adapter": 0, "errors": [0.1, 0.4]}},
        "novelty": 0.2,
        "timing": {"decode_ms": 0.1, "inference_ms": 1.0, "total_ms": 1.5, "queue_ms": 0.2, "batch_size": 2},
    }
    if request.headers["content-type"] == MSGPACK:
        return httpx.Response(200, content=msgpack_numpy.packb(reply), headers={"Content-Type": MSGPACK})
    return httpx.Response(200, json={**reply, "actions": reply["actions"].tolist()})


@pytest.mark.parametrize("encoding", ["msgpack", "json"])
def test_act_reads_the_chunk_the_routing_and_the_timing(encoding: str) -> None:
    result = _client(_act_answer).act("arm", [1.0, 2.0, 3.0, 4.0], "push", encoding=encoding)  # type: ignore[arg-type]
    assert result.actions.dtype == np.float32 and result.actions.tolist() == [[1.0, 2.0]] * 3
    assert result.routing == {"proj_cond": LayerRouting(1, 0, [0.1, 0.4])}
    assert result.timing == Timing(0.1, 1.0, 1.5, 0.2, 2) and result.model_version == 2
    assert result.latency_ms > 0


def test_waiting_ends_on_the_stages_final_status() -> None:
    answers = iter(["queued", "running", "ready"])
    ready = _client(lambda request: httpx.Response(200, json={**STAGE, "status": next(answers)}))
    seen: list[str] = []
    assert (
        ready.wait_for_stage("arm", 1, poll=0.01, on_progress=lambda s: seen.append(s.status)).status
        == "ready"
    )
    assert seen == ["queued", "running", "ready"]
    failed = _client(lambda request: httpx.Response(200, json={**STAGE, "status": "failed", "error": "boom"}))
    with pytest.raises(StageFailedError) as error:
        failed.wait_for_stage("arm", 1, poll=0.01)
    assert error.value.code == "stage_failed" and error.value.stage.error == "boom"
