"""The client's act POSTs on one kept-alive HTTP/1.1 connection per thread, without httpx.

A robot acts many times a second, and each act is a small POST whose answer is a few hundred bytes.
httpx spends about 0.5 ms of Python on such a request (its request and response models, header
normalisation, the connection pool and the h11 parser) against about 0.1 ms for the standard library's
``http.client`` on the same kept-alive socket (measured on loopback: 0.76 ms against 0.24 ms for the
whole round trip of a bare echo server). So ``ClareClient`` sends act over this, and everything else
over httpx. A server closes an idle kept-alive connection (uvicorn after 5 s); a request that finds
its reused connection closed before any answer came is sent once more on a new one, which is safe
because nothing reached the server.
"""

from __future__ import annotations

import http.client
import ssl
import threading
from dataclasses import dataclass
from urllib.parse import urlsplit

# What a reused connection raises when the server had closed it before our request reached it.
_STALE = (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError, ConnectionAbortedError)


@dataclass(frozen=True)
class Reply:
    """One answer: its status, reason phrase, Content-Type and body."""

    status: int
    reason: str
    content_type: str
    body: bytes


class KeepAliveTimeout(Exception):
    """No answer within the timeout; the connection is closed (a late answer would be out of step)."""


class KeepAliveUnavailable(Exception):
    """The server could not be reached, or the connection broke while the request was under way."""


class KeepAlive:
    """POSTs to one server, each thread on its own kept-alive connection (http.client's are not
    thread-safe); ``base_url`` may carry a path prefix, which every ``path`` is appended to."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout: float) -> None:
        parts = urlsplit(base_url.rstrip("/"))
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        self.scheme = parts.scheme
        self.host = parts.hostname
        self.port = parts.port
        self.prefix = parts.path
        self.headers = dict(headers)
        self.timeout = timeout
        self._local = threading.local()
        self._all: list[http.client.HTTPConnection] = []
        self._all_lock = threading.Lock()

    def _connection(self) -> tuple[http.client.HTTPConnection, bool]:
        """This thread's connection and whether it was used before (and so may have gone stale)."""
        connection = getattr(self._local, "connection", None)
        if connection is not None:
            return connection, True
        if self.scheme == "https":
            connection = http.client.HTTPSConnection(
                self.host, self.port, timeout=self.timeout, context=ssl.create_default_context()
            )
        else:
            connection = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        self._local.connection = connection
        with self._all_lock:
            self._all.append(connection)
        return connection, False

    def _discard(self) -> None:
        connection = getattr(self._local, "connection", None)
        self._local.connection = None
        if connection is not None:
            connection.close()
            with self._all_lock:
                if connection in self._all:
                    self._all.remove(connection)

    def post(self, path: str, body: bytes, content_type: str) -> Reply:
        """Send one POST and read its whole answer; raises KeepAliveTimeout or KeepAliveUnavailable."""
        headers = {**self.headers, "Content-Type": content_type, "Content-Length": str(len(body))}
        for _ in range(2):
            connection, reused = self._connection()
            try:
                connection.request("POST", self.prefix + path, body=body, headers=headers)
                response = connection.getresponse()
                data = response.read()
            except TimeoutError as error:
                self._discard()
                raise KeepAliveTimeout(f"no answer within {self.timeout} s") from error
            except _STALE as error:
                self._discard()
                if reused:
                    continue  # the server closed the idle connection: nothing reached it, send again
                raise KeepAliveUnavailable(str(error) or type(error).__name__) from error
            except (OSError, http.client.HTTPException) as error:
                self._discard()
                raise KeepAliveUnavailable(str(error) or type(error).__name__) from error
            if response.will_close:
                self._discard()
            return Reply(response.status, response.reason, response.getheader("content-type", ""), data)
        raise KeepAliveUnavailable("the server closed the connection twice before answering")

    def close(self) -> None:
        """Close every thread's connection; a later post opens a new one."""
        with self._all_lock:
            connections, self._all = self._all, []
        for connection in connections:
            connection.close()
        self._local = threading.local()
