"""uvicorn's h11 protocol with the limits a server facing slow or hostile clients needs.

uvicorn bounds a request's headers in size (h11's incomplete-event limit, set from
``http_max_header_bytes``) and idle keep-alive connections in time, but nothing else: a client that
sends its headers or its body a byte a second, or opens connections and sends nothing, holds them
forever, and enough of them exhaust the file descriptors. This protocol adds:

- a header deadline: a request's headers must be complete ``http_header_timeout_s`` after the
  connection opened or the previous response was sent, else 408 and the connection is closed;
- a body deadline: ``http_body_timeout_s`` plus one second per ``http_body_min_rate`` bytes
  received, counted only while the server is reading (not while it has paused reading because the
  application has not taken what arrived), else the connection is closed;
- a connection bound: beyond ``http_max_connections`` open connections (lowered to stay below the
  process's open-file limit) a new connection is answered 503 and closed at once.

``clare serve`` runs uvicorn with ``http="service.core.http_protocol:LimitedH11Protocol"``; the
limits come from the settings of the process (every API process of ``--workers`` reads its own).
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.core.config import Settings, get_settings

log = logging.getLogger("clare.service.http")

FD_RESERVE = 64  # descriptors kept for the registry, the store, logs and the reader processes
_TICK_S = 0.5
_REFUSED = b"HTTP/1.1 503 Service Unavailable\r\nconnection: close\r\ncontent-length: 0\r\n\r\n"
_TIMED_OUT = b"HTTP/1.1 408 Request Timeout\r\nconnection: close\r\ncontent-length: 0\r\n\r\n"
_WARN_EVERY_S = 10.0


@dataclass(frozen=True)
class HttpLimits:
    max_header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    body_min_rate: int
    keep_alive_s: float
    max_connections: int

    @classmethod
    def from_settings(cls, settings: Settings) -> HttpLimits:
        return cls(
            max_header_bytes=settings.http_max_header_bytes,
            header_timeout_s=settings.http_header_timeout_s,
            body_timeout_s=settings.http_body_timeout_s,
            body_min_rate=settings.http_body_min_rate,
            keep_alive_s=settings.http_keep_alive_s,
            max_connections=connection_bound(settings.http_max_connections),
        )


def connection_bound(wanted: int) -> int:
    """``wanted``, lowered so that open connections stay ``FD_RESERVE`` below the open-file limit."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return wanted
    return max(1, min(wanted, soft - FD_RESERVE))


@lru_cache(maxsize=1)
def _limits() -> HttpLimits:
    return HttpLimits.from_settings(get_settings())


class _Warnings:
    """At most one warning per kind every ``_WARN_EVERY_S`` seconds, with how many were held back."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}
        self.held: dict[str, int] = {}

    def warn(self, kind: str, message: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self.last.get(kind, -_WARN_EVERY_S) < _WARN_EVERY_S:
            self.held[kind] = self.held.get(kind, 0) + 1
            return
        held, self.held[kind], self.last[kind] = self.held.get(kind, 0), 0, now
        log.warning(message + (f" ({held} more since the last warning)" if held else ""), *args)


_warnings = _Warnings()


class LimitedH11Protocol(H11Protocol):
    """H11Protocol with header and body deadlines and a connection bound (see the module)."""

    def __init__(self, config: Any, server_state: Any, app_state: Any, _loop: Any = None) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self.limits = _limits()
        self._timer: asyncio.TimerHandle | None = None
        self._header_deadline: float | None = None
        self._body_deadline: float | None = None
        self._body_cycle: Any = None

    # ------------------------------------------------------------------------------- connections

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        if len(self.connections) >= self.limits.max_connections:
            self.transport = transport
            _warnings.warn(
                "connections", "refused a connection: %d are open (the bound)", self.limits.max_connections
            )
            transport.write(_REFUSED)
            transport.close()
            return
        super().connection_made(transport)
        self._await_headers()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel()
        if self.flow is None:  # refused in connection_made
            return
        super().connection_lost(exc)

    def eof_received(self) -> None:
        if self.flow is not None:
            super().eof_received()

    def handle_websocket_upgrade(self, event: h11.Request) -> None:
        self._cancel()
        self._header_deadline = self._body_deadline = None
        super().handle_websocket_upgrade(event)

    # ------------------------------------------------------------------------------- deadlines

    def data_received(self, data: bytes) -> None:
        if self._body_deadline is not None and self.limits.body_min_rate > 0:
            self._body_deadline += len(data) / self.limits.body_min_rate
        cycle = self.cycle
        super().data_received(data)
        if self.cycle is not cycle and self.cycle is not None:  # a request's headers are complete
            self._header_deadline = None
            self._body_cycle = self.cycle
            self._body_deadline = time.monotonic() + self.limits.body_timeout_s
            self._cancel()  # from the header deadline's timer to the body's ticks
            self._arm()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._body_deadline = None
        if not self.transport.is_closing():
            self._await_headers()

    def _await_headers(self) -> None:
        self._header_deadline = time.monotonic() + self.limits.header_timeout_s
        self._arm()

    def _arm(self) -> None:
        """Check again at the header deadline, or every tick while a body is read (its deadline
        moves with what arrives and while reading is paused)."""
        if self._timer is not None:
            return
        delay = _TICK_S
        if self._body_deadline is None and self._header_deadline is not None:
            delay = max(self._header_deadline - time.monotonic(), 0.0) + 0.01
        self._timer = self.loop.call_later(delay, self._tick)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _tick(self) -> None:
        self._timer = None
        if self.transport is None or self.transport.is_closing():
            return
        now = time.monotonic()
        cycle = self._body_cycle
        reading_body = (
            self._body_deadline is not None and cycle is self.cycle and cycle is not None and cycle.more_body
        )
        if reading_body and self.flow.read_paused:
            self._body_deadline += (
                _TICK_S  # the application has not taken what arrived: not the client's time
            )
        if reading_body and now >= self._body_deadline:
            _warnings.warn("body", "closed a connection whose request body arrived too slowly")
            self.transport.close()
            return
        if self._header_deadline is not None and now >= self._header_deadline and self.cycle_idle():
            _warnings.warn("headers", "closed a connection that sent no complete request headers in time")
            if self.conn.our_state is h11.IDLE:
                self.transport.write(_TIMED_OUT)
            self.transport.close()
            return
        if reading_body or self._header_deadline is not None:
            self._arm()

    def cycle_idle(self) -> bool:
        """True while no request is being answered on this connection (only its headers awaited)."""
        return self.cycle is None or self.cycle.response_complete
