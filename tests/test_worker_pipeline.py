"""The stage pipeline called directly (no Celery): order, publication, idempotence, progress,
cancellation, lost workers, failures, the start-up sweep and evaluation jobs."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import event, func, select, update

from service.registry import leases, stages
from service.registry.jobs import JobKind
from service.registry.models import Adapter, AuditEntry, Discriminator, Evaluation, Job, Lease, Policy, Stage
from service.registry.session import engine_for, session_factory, session_scope
from tests.test_service_support import (
    Api,
    any_db_api_fixture,  # noqa: F401  (fixture)
    api_fixture,  # noqa: F401  (fixture)
)
from tests.test_worker_support import (
    check_registry_matches_checkpoints,
    stage_row,
    submit_stage,
    upload_task,
    wait_for,
)
from worker.lease import LeaseHolder
from worker.monitor import JobMonitor
from worker.pipeline import run_stage_job
from worker.recovery import pending_stages


def _teach(api: Api, tmp_path: Path, tasks: list[str], policy: str = "arm", **hyper: object) -> list[int]:
    stage_ids = []
    for seed, task in enumerate(tasks):
        dataset = upload_task(api, policy, task, seed, tmp_path / f"{policy}-{seed}")
        stage_ids.append(submit_stage(api, policy, dataset, **hyper)["id"])
    return stage_ids


def _count(api: Api, model: type) -> int:
    with session_scope(api.settings.database_url) as session:
        return int(session.scalar(select(func.count()).select_from(model)) or 0)


def test_one_job_learns_every_queued_stage_in_order_and_publishes_rows_that_match(
    any_db_api: Api, tmp_path: Path
) -> None:
    api = any_db_api
    api.create_policy("arm")
    ids = _teach(api, tmp_path, ["task 0", "task 1", "task 2"])
    # The message of the last stage arrives first: the job still learns 1, 2, 3 in that order.
    outcome = run_stage_job(ids[2], api.settings, store=api.store)
    assert outcome.finished == {ids[0]: "ready", ids[1]: "ready", ids[2]: "ready"}
    assert list(outcome.finished) == ids and not outcome.busy
    rows = [stage_row(api, "arm", n) for n in (1, 2, 3)]
    assert [r["status"] for r in rows] == ["ready"] * 3
    for earlier, later in zip(rows, rows[1:], strict=False):
        assert earlier["finished_at"] <= later["started_at"]
    for row in rows:
        assert row["progress"]["phase"] == "ready" and row["error"] is None
        assert row["timings"]["attempt"] == 1 and row["timings"]["adapters"] > 0
        assert row["record"]["tasks"] == [f"task {row['index'] - 1}"]
    assert check_registry_matches_checkpoints(api.settings, api.store, "arm") == 3
    assert api.request("GET", "/v1/policies/arm", role="viewer").json()["current_version"] == 3

    # Redelivered messages find their stages ready: nothing runs, nothing is recorded twice.
    counts = (_count(api, Adapter), _count(api, Discriminator))
    for stage_id in ids:
        assert run_stage_job(stage_id, api.settings, store=api.store).finished == {}
    assert (_count(api, Adapter), _count(api, Discriminator)) == counts
    with session_scope(api.settings.database_url) as session:
        assert session.get(Lease, leases.policy_lease(1)).owner is None  # released


def test_a_stage_trains_with_the_configuration_its_row_holds(
    api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The row's configuration, not one merged again from the model's and the hyperparameters."""
    from worker import pipeline

    api.create_policy("arm")
    (stage_id,) = _teach(api, tmp_path, ["task 0"])
    with session_scope(api.settings.database_url) as session:
        stage = session.get(Stage, stage_id)
        assert stage.config.gamma != 1.25 and "gamma" not in stage.hyperparameters
        stage.config = stage.config.replace(gamma=1.25)
    used: list[float] = []
    real_run = pipeline.run_stage

    def spy(model, data, config, **kwargs):  # type: ignore[no-untyped-def]
        used.append(config.gamma)
        return real_run(model, data, config, **kwargs)

    monkeypatch.setattr(pipeline, "run_stage", spy)
    assert run_stage_job(stage_id, api.settings, store=api.store).finished == {stage_id: "ready"}
    assert used == [1.25] and stage_row(api, "arm", 1)["config"]["gamma"] == 1.25


def test_progress_is_written_at_a_bounded_rate_and_cancel_stops_training(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")
    (stage_id,) = _teach(api, tmp_path, ["task 0"], adapter_steps=5000)
    statements: list[str] = []
    engine = engine_for(api.settings.database_url)

    def count(_conn, _cursor, statement, *_args) -> None:  # type: ignore[no-untyped-def]
        if statement.lstrip().upper().startswith("UPDATE STAGES"):
            statements.append(statement)

    event.listen(engine, "before_cursor_execute", count)
    outcome = {}
    job = threading.Thread(
        target=lambda: outcome.update(
            result=run_stage_job(stage_id, api.settings, store=api.store, progress_interval_s=0.25)
        )
    )
    try:
        job.start()
        progress = wait_for(
            lambda: (
                (p := stage_row(api, "arm", 1)["progress"])["phase"] == "adapters"
                and p["eta_s"] is not None
                and p
            ),
            60,
            "adapter training to report progress",
        )
        assert set(progress) == {"phase", "step", "total", "loss", "eta_s"}
        assert progress["total"] == 5000 and progress["loss"] > 0 and progress["eta_s"] > 0
        began, writes = time.monotonic(), len(statements)
        time.sleep(1.5)
        # Thousands of steps a second would be thousands of writes; the monitor writes about 4 a second.
        assert 2 <= len(statements) - writes <= 1.5 / 0.25 + 3, time.monotonic() - began
        assert stage_row(api, "arm", 1)["progress"]["step"] > progress["step"]
        # Queued behind stage 1 while it trains; once stage 1 is cancelled it cannot follow it.
        (behind,) = _teach(api, tmp_path / "b", ["task 1"])

        response = api.request("POST", "/v1/policies/arm/stages/1/cancel", role="operator")
        assert response.status_code == 200 and response.json()["status"] == "cancelled"
        job.join(timeout=30)
        assert not job.is_alive()
    finally:
        event.remove(engine, "before_cursor_execute", count)
    assert outcome["result"].finished == {stage_id: "cancelled", behind: "failed"}
    assert "stage 1 is cancelled" in stage_row(api, "arm", 2)["error"]
    row = stage_row(api, "arm", 1)
    assert row["status"] == "cancelled" and row["artifact_key"] is None and row["record"] is None
    assert _count(api, Adapter) == _count(api, Discriminator) == 0
    assert api.request("GET", "/v1/policies/arm", role="viewer").json()["current_version"] == 0
    assert api.request("POST", "/v1/policies/arm/stages/1/cancel", role="operator").status_code == 200

    response = api.request("POST", "/v1/policies/arm/stages/2/cancel", role="operator")
    assert response.status_code == 409 and response.json()["error"]["code"] == "stage_finished"

    # The next stage submitted takes number 1 back (the audit log keeps what 1 and 2 were) and learns.
    (again,) = _teach(api, tmp_path / "c", ["task 2"])
    assert [s["index"] for s in api.request("GET", "/v1/policies/arm/stages", role="viewer").json()] == [1]
    assert run_stage_job(again, api.settings, store=api.store).finished == {again: "ready"}
    assert api.request("GET", "/v1/policies/arm", role="viewer").json()["current_version"] == 1
    with session_scope(api.settings.database_url) as session:
        superseded = session.scalars(select(AuditEntry).where(AuditEntry.action == "stage.supersede")).all()
        assert sorted((e.target, e.details["status"]) for e in superseded) == [
            ("arm/stages/1", "cancelled"),
            ("arm/stages/2", "failed"),
        ]


def test_a_job_that_finds_its_policy_busy_ends_at_once_and_the_holder_trains_its_stage(
    api: Api, tmp_path: Path
) -> None:
    """No job waits for a lease (a delayed broker retry, which a broker outage can turn fatal): the
    holder trains every stage queued behind its own."""
    api.create_policy("arm")
    (first,) = _teach(api, tmp_path, ["task 0"], adapter_steps=400)
    outcome = {}
    holder = threading.Thread(
        target=lambda: outcome.update(result=run_stage_job(first, api.settings, store=api.store))
    )
    holder.start()
    try:
        wait_for(lambda: stage_row(api, "arm", 1)["status"] == "running", 60, "stage 1 to run")
        (second,) = _teach(api, tmp_path / "b", ["task 1"])
        began = time.monotonic()
        busy = run_stage_job(second, api.settings, store=api.store)
        assert busy.busy and busy.finished == {} and time.monotonic() - began < 5
        assert stage_row(api, "arm", 2)["status"] == "queued"
    finally:
        holder.join(timeout=300)
    assert outcome["result"].finished == {first: "ready", second: "ready"}
    assert check_registry_matches_checkpoints(api.settings, api.store, "arm") == 2


def _orphan(api: Api, stage_id: int, attempts: int, owner: str, expires_in: float) -> None:
    """What a worker that died mid-stage leaves: the stage running, its lease on the policy."""
    with session_scope(api.settings.database_url) as session:
        stage = session.get(Stage, stage_id)
        stage.status, stage.attempts = "running", attempts
        stage.progress = {"phase": "adapters", "step": 7, "total": 12, "loss": 1.0, "eta_s": 3.0}
        lease = Lease(
            name=leases.policy_lease(stage.policy_id), owner=owner, expires_at=time.time() + expires_in
        )
        session.merge(lease)


def test_a_stage_whose_worker_died_restarts_cleanly_once_its_lease_lapses(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")
    first, second = _teach(api, tmp_path, ["task 0", "task 1"])
    assert run_stage_job(first, api.settings, store=api.store).finished == {first: "ready", second: "ready"}
    (third,) = _teach(api, tmp_path / "c", ["task 2"])

    # The dead worker's lease is still live: the job leaves the stage to it (or to the sweep, once the
    # lease lapses) instead of training beside it.
    _orphan(api, third, attempts=1, owner="dead-host:1:x", expires_in=30)
    busy = run_stage_job(third, api.settings, store=api.store)
    assert busy.finished == {} and busy.busy
    assert stage_row(api, "arm", 3)["status"] == "running"

    _orphan(api, third, attempts=1, owner="dead-host:1:x", expires_in=-1)
    assert run_stage_job(third, api.settings, store=api.store).finished == {third: "ready"}
    row = stage_row(api, "arm", 3)
    assert row["timings"]["attempt"] == 2 and row["progress"]["phase"] == "ready"
    assert check_registry_matches_checkpoints(api.settings, api.store, "arm") == 3


def test_a_stage_that_keeps_losing_its_worker_fails_with_the_reason(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")
    (stage_id,) = _teach(api, tmp_path, ["task 0"])
    _orphan(api, stage_id, attempts=api.settings.stage_max_attempts, owner="dead:1:x", expires_in=-1)
    assert run_stage_job(stage_id, api.settings, store=api.store).finished == {stage_id: "failed"}
    row = stage_row(api, "arm", 1)
    assert "stopped 3 times" in row["error"] and row["progress"]["phase"] == "failed"


def test_a_failing_stage_is_marked_failed_and_the_previous_version_keeps_serving(
    api: Api, tmp_path: Path
) -> None:
    api.create_policy("arm")
    (first,) = _teach(api, tmp_path, ["task 0"])
    run_stage_job(first, api.settings, store=api.store)
    after_first = (_count(api, Adapter), _count(api, Discriminator))
    assert min(after_first) >= 1
    (second,) = _teach(api, tmp_path / "b", ["task 1"])
    with session_scope(api.settings.database_url) as session:
        api.store.delete(session.get(Stage, second).dataset.artifact_key)
    assert run_stage_job(second, api.settings, store=api.store).finished == {second: "failed"}
    row = stage_row(api, "arm", 2)
    assert row["status"] == "failed" and "ArtifactNotFound" in row["error"] and row["artifact_key"] is None
    assert api.request("GET", "/v1/policies/arm", role="viewer").json()["current_version"] == 1
    assert (_count(api, Adapter), _count(api, Discriminator)) == after_first  # stage 1's only
    assert check_registry_matches_checkpoints(api.settings, api.store, "arm") == 1


def test_only_one_worker_holds_a_policy(api: Api) -> None:
    api.create_policy("arm")
    sessions = session_factory(api.settings.database_url)
    a = LeaseHolder(sessions, leases.policy_lease(1), ttl_s=0.5, owner="a")
    b = LeaseHolder(sessions, leases.policy_lease(1), ttl_s=0.5, owner="b")
    assert a.acquire() and not b.acquire() and a.acquire()  # re-entrant for its owner
    assert a.renew() and not b.renew()
    time.sleep(0.6)
    assert b.acquire() and not a.renew() and not a.acquire()
    b.release()
    assert b.state().owner is None and a.acquire()
    with pytest.raises(ValueError, match="ttl"):
        LeaseHolder(sessions, leases.policy_lease(1), ttl_s=0)


def test_monitor_reports_a_lost_lease_and_a_cancelled_stage(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")
    (stage_id,) = _teach(api, tmp_path, ["task 0"])
    sessions = session_factory(api.settings.database_url)
    with session_scope(api.settings.database_url) as session:
        session.execute(update(Stage).values(status="running"))
    held = LeaseHolder(sessions, leases.policy_lease(1), ttl_s=0.3, owner="me")
    assert held.acquire()

    def report(session, progress):  # type: ignore[no-untyped-def]
        return stages.report_progress(session, stage_id, progress)

    with JobMonitor(sessions, f"stage {stage_id}", report, held, interval_s=0.05) as monitor:
        monitor.progress("adapters", 1, 10, 0.5)
        wait_for(lambda: stage_row(api, "arm", 1)["progress"]["step"] == 1, 5, "the progress write")
        with session_scope(api.settings.database_url) as session:
            session.execute(update(Lease).values(owner="thief", expires_at=time.time() + 60))
        wait_for(monitor.lost.is_set, 5, "the lost lease")
        with pytest.raises(Exception, match="lease passed to another worker"):
            monitor.progress("adapters", 2, 10, 0.5)
    with session_scope(api.settings.database_url) as session:
        session.execute(update(Stage).values(status="cancelled"))
        session.execute(update(Lease).values(owner="me"))
    with JobMonitor(sessions, f"stage {stage_id}", report, held, interval_s=0.05) as monitor:
        wait_for(monitor.cancelled.is_set, 5, "the cancellation")
        with pytest.raises(Exception, match="was cancelled"):
            monitor.progress("discriminators", 1, 10, float("nan"))


def test_start_up_sweep_lists_the_lowest_pending_stage_of_each_policy(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")
    api.create_policy("leg")
    arm = _teach(api, tmp_path, ["task 0", "task 1"], policy="arm")
    leg = _teach(api, tmp_path, ["task 0"], policy="leg")
    assert pending_stages(api.settings) == [arm[0], leg[0]]
    with session_scope(api.settings.database_url) as session:
        session.get(Stage, arm[0]).status = "ready"
        session.get(Stage, leg[0]).status = "running"
    assert pending_stages(api.settings) == [arm[1], leg[0]]
    with session_scope(api.settings.database_url) as session:
        session.execute(update(Stage).values(status="failed"))
    assert pending_stages(api.settings) == []


@pytest.mark.sim
def test_evaluation_jobs_store_success_rates_of_every_learned_task(api: Api, tmp_path: Path) -> None:
    from clare.data import FeatureSchema
    from clare.sim.tasks import get_task
    from worker.evaluation import run_evaluation_job

    meta = FeatureSchema(state_dim=39, action_dim=4)
    api.create_policy("sawyer", meta)
    response = api.request("POST", "/v1/policies/sawyer/evaluations", role="operator", json={})
    assert response.status_code == 422 and response.json()["error"]["code"] == "nothing_learned"
    # A task by its Meta-World id, another by its instruction as an operator typed it.
    for seed, task in enumerate(["reach-v3", get_task("button-press").instruction.capitalize() + "."]):
        dataset = upload_task(api, "sawyer", task, seed, tmp_path / task[:8], meta)
        submit_stage(api, "sawyer", dataset)
    run_stage_job(1, api.settings, store=api.store)

    response = api.request(
        "POST", "/v1/policies/sawyer/evaluations", role="operator", json={"rollouts": 2, "max_steps": 12}
    )
    assert response.status_code == 202, response.text
    body = response.json()
    assert body["version"] == 2
    assert body["tasks"] == [{"task_index": 1, "task": "reach"}, {"task_index": 2, "task": "button-press"}]
    assert api.queue.jobs == [(JobKind.EVALUATION, body["job_id"])]
    with session_scope(api.settings.database_url) as session:
        params = session.get(Job, body["job_id"]).params
    assert (params["version"], params["rollouts"], params["max_steps"]) == (2, 2, 12)
    job = f"/v1/policies/sawyer/evaluations/jobs/{body['job_id']}"
    assert body["status"] == "queued"
    assert api.request("GET", job, role="viewer").json()["status"] == "queued"
    rates = run_evaluation_job(body["job_id"], api.settings, store=api.store)
    assert rates is not None
    assert set(rates) == {1, 2} and all(0.0 <= r <= 1.0 for r in rates.values())
    followed = api.request("GET", job, role="viewer").json()
    assert followed["status"] == "done" and followed["version"] == 2 and followed["finished_at"]
    assert followed["success_rates"] == {str(n): rate for n, rate in rates.items()}
    assert api.request("GET", "/v1/policies/sawyer/evaluations/jobs/999", role="viewer").status_code == 404
    assert run_evaluation_job(body["job_id"], api.settings, store=api.store) is None  # done: not again
    again = api.request(
        "POST", "/v1/policies/sawyer/evaluations", role="operator", json={"rollouts": 2, "max_steps": 12}
    )
    run_evaluation_job(again.json()["job_id"], api.settings, store=api.store)  # replaces, never duplicates
    listed = api.request("GET", "/v1/policies/sawyer/evaluations", role="viewer").json()
    assert [(e["task"], e["task_index"], e["stage_index"], e["rollouts"]) for e in listed] == [
        ("reach", 1, 2, 2),
        ("button-press", 2, 2, 2),
    ]
    assert _count(api, Evaluation) == 2

    response = api.request("POST", "/v1/policies/sawyer/evaluations", role="operator", json={"version": 5})
    assert response.status_code == 404 and response.json()["error"]["code"] == "unknown_version"


def test_a_service_evaluation_plays_the_episodes_the_benchmark_plays(
    api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 24: the worker steps 16 simulators at once and the benchmark 64, and with one noise draw
    per batch the same model and seed gave other episodes. Paired evaluation seeds every episode and
    chunk on its own, so the two play the same episodes."""
    from clare.data import FeatureSchema
    from clare.sim import rollout
    from service.registry.versions import VersionLoader
    from worker.evaluation import run_evaluation_job

    meta = FeatureSchema(state_dim=39, action_dim=4)
    api.create_policy("sawyer", meta)
    submit_stage(api, "sawyer", upload_task(api, "sawyer", "reach-v3", 0, tmp_path / "reach", meta))
    run_stage_job(1, api.settings, store=api.store)
    played: list[dict] = []
    evaluate = rollout.Evaluator.evaluate

    def recording(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        played.append(evaluate(self, *args, **kwargs))
        return played[-1]

    monkeypatch.setattr(rollout.Evaluator, "evaluate", recording)
    body = {"rollouts": 20, "max_steps": 16, "seed": 3}
    job = api.request("POST", "/v1/policies/sawyer/evaluations", role="operator", json=body).json()
    assert run_evaluation_job(job["job_id"], api.settings, store=api.store) is not None
    with session_scope(api.settings.database_url) as session:
        policy_id = session.scalars(select(Policy.id)).one()
    model = VersionLoader(session_factory(api.settings.database_url), api.store, tmp_path / "cache").load(
        policy_id, 1
    )
    with rollout.Evaluator("state", max_envs=64, max_steps=16) as bench:
        benchmark = evaluate(bench, rollout.PolicyChunks(model), ["reach"], 20, progress=False, seed=3)
    episodes = [(e.seed, e.success, e.steps, e.episode_return) for e in played[-1]["reach"].episodes]
    assert episodes == [(e.seed, e.success, e.steps, e.episode_return) for e in benchmark["reach"].episodes]
    assert len({e[3] for e in episodes}) == 20  # twenty different episodes


def test_evaluations_reject_tasks_and_policies_the_simulator_does_not_have(api: Api, tmp_path: Path) -> None:
    api.create_policy("arm")  # a 4-dimensional state: not a Meta-World observation
    (stage_id,) = _teach(api, tmp_path, ["task 0"])
    run_stage_job(stage_id, api.settings, store=api.store)
    response = api.request("POST", "/v1/policies/arm/evaluations", role="operator", json={})
    assert response.status_code == 422 and response.json()["error"]["code"] == "not_simulatable"

    from clare.data import FeatureSchema

    api.create_policy("sawyer", FeatureSchema(state_dim=39, action_dim=4))
    dataset = upload_task(api, "sawyer", "fold the laundry", 0, tmp_path / "x", FeatureSchema(39, 4))
    submit_stage(api, "sawyer", dataset)
    with session_scope(api.settings.database_url) as session:  # pretend it was learned
        session.execute(
            update(Stage).where(Stage.policy_id == 2).values(status="ready", artifact_key="0" * 64)
        )
        session.execute(update(Policy).where(Policy.id == 2).values(current_version=1))
    response = api.request("POST", "/v1/policies/sawyer/evaluations", role="operator", json={})
    assert response.status_code == 422 and response.json()["error"]["code"] == "unknown_sim_task"
    message = response.json()["error"]["message"]
    assert "fold the laundry" in message and "accepted" in message and "hammer" in message
    response = api.request("POST", "/v1/policies/sawyer/evaluations", role="robot", json={})
    assert response.status_code == 403
    assert api.queue.jobs == []


def test_sim_task_names_accept_names_ids_and_instructions_in_any_case() -> None:
    from clare.sim.tasks import get_task
    from service.jobs.evaluations import accepted_tasks, sim_task

    hammer = get_task("hammer")
    for text in ("hammer", "hammer-v3", " Hammer-V3 ", hammer.instruction, hammer.instruction.upper() + "."):
        assert sim_task(text) == hammer, text
    assert sim_task("fold the laundry") is None
    assert "'hamer' is closest to 'hammer'" in accepted_tasks(["hamer"])


def test_a_failed_evaluation_job_says_why(api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.registry import jobs
    from worker import evaluation

    api.create_policy("arm")
    with session_scope(api.settings.database_url) as session:
        job = jobs.create(
            session, JobKind.EVALUATION, {"version": 1, "rollouts": 1, "max_steps": 1}, policy_id=1
        )
        session.commit()
        job_id = job.id

    def broken(*_: object) -> dict[int, float]:
        raise RuntimeError("the simulator crashed")

    monkeypatch.setattr(evaluation, "_evaluate", broken)
    with pytest.raises(RuntimeError):
        evaluation.run_evaluation_job(job_id, api.settings, store=api.store)
    followed = api.request("GET", f"/v1/policies/arm/evaluations/jobs/{job_id}", role="viewer").json()
    assert followed["status"] == "failed" and "the simulator crashed" in followed["error"]
    from clare_client import ClareClient

    client = ClareClient.from_httpx(api.client, api.keys["viewer"])
    assert client.get_evaluation_job("arm", job_id).error == followed["error"]
