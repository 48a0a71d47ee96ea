"""Logs that stay readable through an outage: one warning when a dependency (the registry database,
the broker) first fails, silence while it keeps failing, and one summary once it answers again.

Without this a database outage logged one warning per act request in the API (about 350 in 70 s at
5 Hz) and one a second in a worker. Every place of a process that meets the dependency reports to the
same ``Outage`` (``registry_outage``, ``broker_outage``): ``failed`` on an error, ``ok`` on a success,
so an outage is one line however many paths run into it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("clare.outage")


class Outage:
    """Whether ``what`` is down now, since when, and how often it failed meanwhile."""

    def __init__(self, what: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.what = what
        self.clock = clock
        self._lock = threading.Lock()
        self._began: float | None = None
        self._failures = 0

    @property
    def down(self) -> bool:
        return self._began is not None

    def failed(self, where: str, error: BaseException | str) -> None:
        """``where`` could not reach it; only the first failure of an outage is logged."""
        reason = error if isinstance(error, str) else type(error).__name__
        with self._lock:
            self._failures += 1
            if self._began is not None:
                return
            self._began = self.clock()
        log.warning(
            "%s unreachable (%s: %s); further failures are counted, not logged, until it answers",
            self.what,
            where,
            reason,
        )

    def ok(self) -> None:
        """It answered: ends an outage under way with its summary."""
        if self._began is None:  # the common case, without the lock
            return
        with self._lock:
            if self._began is None:
                return
            lasted, failures = self.clock() - self._began, self._failures
            self._began, self._failures = None, 0
        log.warning("%s reachable again after %.1f s; %d failures meanwhile", self.what, lasted, failures)


registry_outage = Outage("registry database")
broker_outage = Outage("broker")
