"""The client's act POSTs on one kept-alive HTTP/1.1 connection per thread, without httpx.

A robot acts many times a second, and each act is a small POST whose answer is a few hundred bytes,
so the client's own cost is paid on every control step. httpx spends about 0.5 ms of Python on such
a request (its request and response models, header normalisation, the connection pool and the h11
parser) against about 0.1 ms for the standard library's ``http.client`` on the same kept-alive socket
(measured on loopback: 0.76 ms against 0.24 ms for the whole round trip of a bare echo server), and
``http.client`` in turn spends most of its share building the request a header at a time and parsing
the answer's headers with ``email.parser`` (about 0.1-0.2 ms of each act with the caches a model
call leaves cold). So a connection here writes each request (its header block made once) in one
send and reads the answer itself: a status line, headers, and a body framed by Content-Length or
chunked, or running to the close. A server closes an idle kept-alive connection (uvicorn after
5 s); a request that finds its reused connection closed before any answer came is sent once more on
a new one, which is safe because nothing reached the server.
"""

from __future__ import annotations

import socket
import ssl
import threading
from dataclasses import dataclass
from urllib.parse import urlsplit

MAX_HEAD_BYTES = 65536  # an answer's status line and headers together; a longer one is refused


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


class _Stale(Exception):
    """The connection was closed before any byte of the answer arrived."""


class _Connection:
    """One open HTTP/1.1 connection: writes a request, reads its answer (``exchange``)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = b""

    def exchange(self, request: bytes) -> tuple[Reply, bool]:
        """The answer to ``request`` (written whole) and whether the server will close the connection."""
        try:
            self.sock.sendall(request)
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError) as error:
            raise _Stale(str(error)) from error
        status, reason, headers = self._head(first=True)
        while 100 <= status < 200:  # interim answers (100 Continue) precede the real one
            status, reason, headers = self._head(first=False)
        body, to_close = self._body(headers)
        closing = to_close or "close" in headers.get("connection", "").lower()
        return Reply(status, reason, headers.get("content-type", ""), body), closing

    def _recv(self, first: bool = False) -> bytes:
        try:
            data = self.sock.recv(65536)
        except (ConnectionResetError, ConnectionAbortedError) as error:
            if first and not self.buffer:
                raise _Stale(str(error)) from error
            raise
        return data

    def _head(self, first: bool) -> tuple[int, str, dict[str, str]]:
        while b"\r\n\r\n" not in self.buffer:
            if len(self.buffer) > MAX_HEAD_BYTES:
                raise KeepAliveUnavailable(f"the answer's headers exceed {MAX_HEAD_BYTES} bytes")
            data = self._recv(first)
            if not data:
                if first and not self.buffer:
                    raise _Stale("the server closed the connection")
                raise KeepAliveUnavailable("the server closed the connection in the middle of its answer")
            self.buffer += data
        head, _, self.buffer = self.buffer.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        version, _, rest = lines[0].partition(" ")
        code, _, reason = rest.partition(" ")
        if not version.startswith("HTTP/") or not code.isdigit():
            raise KeepAliveUnavailable(f"not an HTTP answer: {lines[0][:80]!r}")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        return int(code), reason, headers

    def _read(self, count: int) -> bytes:
        while len(self.buffer) < count:
            data = self._recv()
            if not data:
                raise KeepAliveUnavailable("the server closed the connection in the middle of its answer")
            self.buffer += data
        data, self.buffer = self.buffer[:count], self.buffer[count:]
        return data

    def _line(self) -> bytes:
        while b"\r\n" not in self.buffer:
            data = self._recv()
            if not data:
                raise KeepAliveUnavailable("the server closed the connection in the middle of its answer")
            self.buffer += data
        line, _, self.buffer = self.buffer.partition(b"\r\n")
        return line

    def _body(self, headers: dict[str, str]) -> tuple[bytes, bool]:
        """The body and whether it ran to the connection's close."""
        if "chunked" in headers.get("transfer-encoding", "").lower():
            chunks = []
            while True:
                size = int(self._line().split(b";", 1)[0].strip() or b"0", 16)
                if size == 0:
                    while self._line():  # trailers, up to the empty line
                        pass
                    return b"".join(chunks), False
                chunks.append(self._read(size))
                self._line()
        length = headers.get("content-length")
        if length is not None:
            return self._read(int(length)), False
        while data := self._recv():  # no framing: the body runs to the close
            self.buffer += data
        body, self.buffer = self.buffer, b""
        return body, True

    def close(self) -> None:
        self.sock.close()


class KeepAlive:
    """POSTs to one server, each thread on its own kept-alive connection (a connection carries one
    exchange at a time); ``base_url`` may carry a path prefix, which every ``path`` is appended to."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout: float) -> None:
        parts = urlsplit(base_url.rstrip("/"))
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        for name, value in headers.items():
            if any(c in f"{name}{value}" for c in "\r\n\0") or not name or ":" in name:
                raise ValueError(f"not a valid header: {name!r}")
        self.scheme = parts.scheme
        self.host = parts.hostname
        self.port = parts.port or (443 if parts.scheme == "https" else 80)
        self.prefix = parts.path
        self.timeout = timeout
        host = f"[{self.host}]" if ":" in self.host else self.host
        authority = host if parts.port is None else f"{host}:{parts.port}"
        lines = [f"Host: {authority}", *(f"{name}: {value}" for name, value in headers.items())]
        self._head = "".join(f"{line}\r\n" for line in lines)
        self._local = threading.local()
        self._all: list[_Connection] = []
        self._all_lock = threading.Lock()

    def _connection(self) -> tuple[_Connection, bool]:
        """This thread's connection and whether it was used before (and so may have gone stale)."""
        connection = getattr(self._local, "connection", None)
        if connection is not None:
            return connection, True
        sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.scheme == "https":
            sock = ssl.create_default_context().wrap_socket(sock, server_hostname=self.host)
        connection = _Connection(sock)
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
        request = (
            f"POST {self.prefix}{path} HTTP/1.1\r\n{self._head}Content-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        ).encode("latin-1") + body
        for _ in range(2):
            try:
                connection, reused = self._connection()
                reply, closing = connection.exchange(request)
            except TimeoutError as error:
                self._discard()
                raise KeepAliveTimeout(f"no answer within {self.timeout} s") from error
            except _Stale as error:
                self._discard()
                if reused:
                    continue  # the server closed the idle connection: nothing reached it, send again
                raise KeepAliveUnavailable(str(error)) from error
            except KeepAliveUnavailable:
                self._discard()
                raise
            except (OSError, ValueError) as error:  # refused, reset, TLS; a malformed chunk size
                self._discard()
                raise KeepAliveUnavailable(str(error) or type(error).__name__) from error
            if closing:
                self._discard()
            return reply
        raise KeepAliveUnavailable("the server closed the connection twice before answering")

    def close(self) -> None:
        """Close every thread's connection; a later post opens a new one."""
        with self._all_lock:
            connections, self._all = self._all, []
        for connection in connections:
            connection.close()
        self._local = threading.local()
