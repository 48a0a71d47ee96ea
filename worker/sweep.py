"""The periodic sweep: every running worker, while it is idle, looks for work that nothing will do.

A stage is stranded when it is pending (queued or running) and no live lease covers its policy: its
worker was killed (``running`` under a lapsed lease) or its broker message is gone (Redis restarted
with the message in memory, a SIGKILLed consumer of kombu's SQLite transport). The start-up sweep
(``worker.recovery``) finds those once; this one finds them every ``CLARE_STAGE_SWEEP_S`` seconds
for as long as the worker runs, so no stage waits for some worker to restart.

A stage seen stranded by one sweep may only be a message on its way; it is re-sent when the next
sweep, a whole interval later, still finds it stranded while this worker is idle (an idle worker
would have been handed a message that existed), and then at most once per ``resend_after_s``.
Jobs of the ``jobs`` table (pre-training, evaluations) queued or running under a lapsed lease are
re-sent by the same rule. The jobs
themselves take leases and sort out order, so a message too many costs one no-op.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from kombu.exceptions import OperationalError as KombuOperationalError
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.core.errors import registry_unreachable
from service.core.outage import broker_outage, registry_outage
from service.registry import jobs, leases, stages
from service.registry.jobs import JobKind

log = logging.getLogger("clare.worker.sweep")
# What a send raises while the broker cannot be reached (kombu's wrapper, or the socket's own error).
BROKER_ERRORS = (KombuOperationalError, ConnectionError, TimeoutError)


def stranded_stages(session: Session, now: float) -> list[int]:
    """The lowest pending stage of every policy whose lease is free or lapsed."""
    lowest = stages.lowest_pending(session)
    policies = {stage_id: stages.policy_of(session, stage_id) for stage_id in lowest}
    free = leases.lapsed(session, [leases.policy_lease(p) for p in policies.values()], now)
    return [stage_id for stage_id in lowest if leases.policy_lease(policies[stage_id]) in free]


@dataclass
class Sweeper:
    """One worker's sweep. ``send_stage`` / ``send_job`` put a job on the broker; ``idle`` says
    whether this worker runs nothing (a busy worker could not take the work anyway)."""

    sessions: sessionmaker[Session]
    send_stage: Callable[[int], None]
    send_job: Callable[[JobKind, int], None]
    idle: Callable[[], bool]
    resend_after_s: float
    clock: Callable[[], float] = time.time
    _seen: dict[tuple[str, int], float] = field(default_factory=dict)
    _sent: dict[tuple[str, int], float] = field(default_factory=dict)

    def sweep(self) -> list[tuple[str, int]]:
        """One look at the registry; the (kind, id) pairs it re-sent."""
        if not self.idle():
            self._seen.clear()  # a busy worker's observations say nothing about lost messages
            return []
        now = self.clock()
        with self.sessions() as session:
            found: list[tuple[str, int]] = [("stage", i) for i in stranded_stages(session, now)]
            found += [(kind, i) for kind in JobKind for i in jobs.orphaned(session, kind, now)]
        self._seen = {item: self._seen.get(item, now) for item in found}
        resent = []
        for item, first_seen in self._seen.items():
            if first_seen == now or now - self._sent.get(item, -float("inf")) < self.resend_after_s:
                continue
            if item[0] == "stage":
                self.send_stage(item[1])
            else:
                self.send_job(JobKind(item[0]), item[1])
            self._sent[item] = now
            resent.append(item)
        if resent:
            log.info("sweep re-sent %s", resent)
        return resent


class SweepThread:
    """Runs ``sweeper.sweep()`` every ``interval_s`` on a daemon thread until ``stop()``; a sweep that
    fails (the registry is down) is logged and tried again at the next interval."""

    def __init__(self, sweeper: Sweeper, interval_s: float) -> None:
        self.sweeper = sweeper
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clare-sweep", daemon=True)

    def start(self) -> SweepThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.interval_s + 5)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.sweeper.sweep()
            except SQLAlchemyError as error:
                if registry_unreachable(error):
                    registry_outage.failed("the periodic sweep", error)
                else:
                    log.warning("sweep skipped: %s", type(error).__name__)
            except BROKER_ERRORS as error:  # a re-send met a broker outage: the next sweep sends again
                broker_outage.failed("the periodic sweep's re-send", error)
            except Exception:  # noqa: BLE001 - the sweep must outlive any one failure
                log.exception("sweep failed")
            else:
                registry_outage.ok()
