"""Logs through an outage: one warning when the registry first fails, none while it stays down, one
summary once it answers. Before, the API logged a warning per act request (about 350 in a 70 s
PostgreSQL outage at 5 Hz) and a worker one a second."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url

from service.core.config import Settings
from service.core.outage import Outage, registry_outage
from service.registry import leases
from service.registry.session import session_factory
from service.registry.transitions import Progress
from tests.servers import TcpProxy
from tests.test_service_support import make_api
from worker.lease import LeaseHolder
from worker.monitor import JobMonitor

BODY = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "task 0", "seed": 1}


def _outage_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.levelno >= logging.WARNING and "registry" in r.getMessage()
    ]


def test_an_outage_is_one_warning_and_one_summary_however_often_it_is_met() -> None:
    now = [0.0]
    outage = Outage("thing", clock=lambda: now[0])
    messages: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: messages.append(record.getMessage())  # type: ignore[method-assign]
    logging.getLogger("clare.outage").addHandler(handler)
    try:
        outage.ok()  # nothing under way: nothing to say
        for _ in range(50):
            outage.failed("here", ConnectionError("refused"))
        now[0] = 12.5
        outage.ok()
        outage.ok()
        outage.failed("there", "timeout")
    finally:
        logging.getLogger("clare.outage").removeHandler(handler)
    quiet = "further failures are counted, not logged, until it answers"
    assert messages == [
        f"thing unreachable (here: ConnectionError); {quiet}",
        "thing reachable again after 12.5 s; 50 failures meanwhile",
        f"thing unreachable (there: timeout); {quiet}",
    ]
    assert outage.down


@pytest.mark.postgres
def test_act_through_a_registry_outage_logs_it_once_then_a_summary(
    settings: Settings, postgres_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    direct = make_url(postgres_url)
    proxy = TcpProxy(direct.host or "127.0.0.1", direct.port or 5432)
    through = direct.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    settings = settings.model_copy(update={"database_url": through, "serving_refresh_s": 0.0})
    registry_outage.ok()  # an earlier test's outage is not this one's
    try:
        for api in make_api(settings):
            api.create_policy("arm")
            assert api.request("POST", "/v1/policies/arm/act", role="robot", json=BODY).status_code == 200
            caplog.clear()
            with caplog.at_level(logging.WARNING):
                proxy.cut()
                statuses = [
                    api.request("POST", "/v1/policies/arm/act", role="robot", json=BODY).status_code
                    for _ in range(30)
                ]
                statuses.append(api.request("GET", "/v1/policies", role="viewer").status_code)
                proxy.restore()
                assert api.request("POST", "/v1/policies/arm/act", role="robot", json=BODY).status_code == 200
            assert set(statuses[:-1]) <= {200, 503} and statuses[-1] == 503
            lines = _outage_lines(caplog)
            assert len(lines) == 2, lines
            assert lines[0].startswith("registry database unreachable")
            assert lines[1].startswith("registry database reachable again")
            assert int(lines[1].split("; ")[1].split()[0]) >= len(statuses)  # every request met it
    finally:
        proxy.close()


@pytest.mark.postgres
def test_a_monitor_through_a_registry_outage_logs_it_once_then_a_summary(
    settings: Settings, postgres_url: str, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    from service.registry import migrate

    migrate.upgrade(postgres_url)
    direct = make_url(postgres_url)
    proxy = TcpProxy(direct.host or "127.0.0.1", direct.port or 5432)
    through = direct.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    sessions = session_factory(through)
    lease = LeaseHolder(sessions, leases.job_lease(1), ttl_s=30)
    assert lease.acquire()
    registry_outage.ok()
    reports: list[Progress] = []

    def report(_session: object, progress: Progress) -> bool:
        reports.append(progress)
        return True

    try:
        with caplog.at_level(logging.WARNING), JobMonitor(sessions, "job 1", report, lease, 0.05):
            time.sleep(0.3)
            proxy.cut()
            time.sleep(1.5)  # about 30 ticks, every one failing
            proxy.restore()
            deadline = time.monotonic() + 20
            while registry_outage.down and time.monotonic() < deadline:
                time.sleep(0.1)
        lines = _outage_lines(caplog)
        assert len(lines) == 2, lines
        assert "job 1: progress and lease renewal" in lines[0] and "reachable again" in lines[1]
    finally:
        proxy.close()
