"""The client side of the persistent act connection (``/v1/policies/{policy}/act/ws``).

A robot that acts many times a second saves the HTTP request and response framing of every call on
one open websocket. ``ActSocket`` opens it, reads the metadata handshake (the policy's schema, the
version serving, the chunk size) and then sends msgpack observations and reads the answers, one at a
time. ``ClareClient(..., act_transport="websocket")`` uses one per policy and falls back to HTTP when
the connection cannot be opened (an older server, a proxy that does not upgrade).
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

from websockets.exceptions import InvalidHandshake, WebSocketException
from websockets.sync.client import ClientConnection, connect

from clare_client import msgpack_numpy
from clare_client.models import SocketMetadata, decode


class SocketUnavailable(Exception):
    """The websocket could not be opened or broke; the caller may use HTTP instead."""


class SocketTimeout(Exception):
    """No answer within the timeout; the connection is closed (a late answer would be out of step)."""


class SocketRefused(Exception):
    """The server answered the handshake with an error body (a refused key, an unknown policy)."""

    def __init__(self, error: dict[str, Any]) -> None:
        super().__init__(f"{error.get('code')}: {error.get('message')}")
        self.error = error


def socket_url(base_url: str, policy: str) -> str:
    """``http(s)://host/prefix`` -> ``ws(s)://host/prefix/v1/policies/{policy}/act/ws``."""
    scheme, _, rest = base_url.rstrip("/").partition("://")
    return f"{'wss' if scheme == 'https' else 'ws'}://{rest}/v1/policies/{policy}/act/ws"


class ActSocket:
    """One open act connection to one policy; ``act`` is serialised, as frames on one socket must be."""

    def __init__(self, url: str, headers: dict[str, str], timeout: float) -> None:
        self.timeout = timeout
        self._lock = threading.Lock()
        self._stack = contextlib.ExitStack()
        try:
            self._connection: ClientConnection = self._stack.enter_context(
                connect(url, additional_headers=headers, open_timeout=timeout, max_size=None)
            )
            first = msgpack_numpy.unpackb(self._connection.recv(timeout=timeout))
        except (OSError, InvalidHandshake, WebSocketException, TimeoutError, ValueError) as error:
            self._stack.close()
            raise SocketUnavailable(f"{url}: {error}") from error
        if isinstance(first, dict) and "error" in first:
            self.close()
            raise SocketRefused(first["error"])
        self.metadata = decode(SocketMetadata, first)

    def act(self, body: dict[str, Any]) -> dict[str, Any]:
        """Send one observation (the act body), return the answer: the act answer's fields (``actions``
        a float32 array), or ``{"error": {...}}``."""
        with self._lock:
            try:
                self._connection.send(msgpack_numpy.packb(body))
                return msgpack_numpy.unpackb(self._connection.recv(timeout=self.timeout))
            except TimeoutError as error:
                self.close()
                raise SocketTimeout(f"no answer within {self.timeout} s") from error
            except (OSError, WebSocketException) as error:
                raise SocketUnavailable(str(error)) from error

    def close(self) -> None:
        self._stack.close()
