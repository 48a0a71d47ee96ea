"""Registry writes that outlive a database outage: retried with backoff while the registry cannot be
reached, for up to ``CLARE_REGISTRY_RETRY_S``, instead of killing the job that made them.

Only "cannot reach the registry" errors are retried (``service.core.errors.registry_unreachable``); a
statement the database refuses is raised at once. Every call wrapped here is one transaction that
either committed or rolled back, so running it again is safe. An outage is logged once, with a summary
when the registry answers again (``service.core.outage``), not once per retry.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy.exc import SQLAlchemyError

from service.core.errors import registry_unreachable
from service.core.outage import registry_outage

T = TypeVar("T")
FIRST_DELAY_S = 0.5
MAX_DELAY_S = 5.0


def with_registry_retry(
    call: Callable[[], T],
    what: str,
    budget_s: float,
    *,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> T:
    """``call()``, run again after 0.5, 1, 2, 4, 5, 5 ... seconds while the registry is unreachable, until
    ``budget_s`` has passed; then its last error is raised."""
    deadline = clock() + budget_s
    delay = FIRST_DELAY_S
    while True:
        try:
            result = call()
        except SQLAlchemyError as error:
            if not registry_unreachable(error) or clock() + delay > deadline:
                raise
            registry_outage.failed(f"{what} (retried for up to {budget_s:.0f} s)", error)
        else:
            registry_outage.ok()
            return result
        sleep(delay)
        delay = min(delay * 2, MAX_DELAY_S)
