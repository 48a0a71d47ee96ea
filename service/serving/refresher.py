"""The background refresher of one API process: every refresh interval it reads the published versions
from the registry and loads each new one before swapping it in, so the first act after a stage is
ready answers from the new version, without any act having to notice it and without waiting for a
load. Its first pass warms the process: until the versions published at start are loaded, ``warming``
names their policies and /readyz answers 503.

One thread per API process, started and stopped by the app's lifespan; it never stops on an error
(a registry outage is logged and retried on the next pass)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

log = logging.getLogger("clare.service.serving")

MIN_INTERVAL_S = 0.1  # a refresh interval of 0 (act re-reads the registry every call) polls this often


class Refreshable(Protocol):
    """What the refresher keeps fresh: the serving pool (service.serving.pool.ServingPool). Named as a
    protocol so that what depends on the refresher (the app's services) does not import the pool's
    registry reads through it."""

    def published(self) -> list[tuple[int, str, int]]: ...

    def refresh(self, rows: list[tuple[int, str, int]] | None = None) -> list[str]: ...


class Refresher:
    """Keeps ``pool``'s models at the registry's current versions, one pass every ``interval_s``."""

    def __init__(self, pool: Refreshable, interval_s: float) -> None:
        self.pool = pool
        self.interval_s = max(interval_s, MIN_INTERVAL_S)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._warming: list[str] = []
        self._failing = False

    @property
    def warming(self) -> list[str]:
        """Names of the policies whose versions published at start are not loaded yet."""
        return list(self._warming)

    def start(self) -> None:
        """Read what to warm (one query, so /readyz says warming from the first request on) and start
        the thread that loads it and then keeps it fresh."""
        try:
            rows = self.pool.published()
        except Exception as error:  # noqa: BLE001 - an unreachable registry is /readyz's to report
            log.warning("serving refresher: registry unreadable at start (%s); warming nothing", error)
            rows = []
        self._warming = [name for _, name, _ in rows]
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(rows,), name="serving-refresher", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Ask the thread to stop and wait for it (a load under way finishes first)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self, warm: list[tuple[int, str, int]]) -> None:
        if warm:
            started = time.monotonic()
            log.info("warming %d policies: %s", len(warm), ", ".join(name for _, name, _ in warm))
            self._pass(warm)
            log.info("warmed in %.1f s", time.monotonic() - started)
        self._warming = []
        while not self._stop.wait(self.interval_s):
            self._pass(None)

    def _pass(self, rows: list[tuple[int, str, int]] | None) -> None:
        try:
            self.pool.refresh(rows)
        except Exception as error:  # noqa: BLE001 - the next pass tries again
            if not self._failing:  # once per outage, not once a second
                log.warning("serving refresher: %s; retrying every %.1f s", error, self.interval_s)
            self._failing = True
            return
        if self._failing:
            log.info("serving refresher: the registry answers again")
        self._failing = False
