"""The client's act POSTs on a kept-alive connection, against servers of the test's own: one
connection per thread, kept, replaced when the server closed it, answers framed every way HTTP/1.1
frames them read whole, and every failure told apart (unavailable, timeout)."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from clare_client import ClareClient, ClientError
from clare_client.keepalive import KeepAlive, KeepAliveTimeout, KeepAliveUnavailable

STATE = [0.1, -0.2, 0.3, 0.0]


class Recorder(BaseHTTPRequestHandler):
    """Answers every POST with its path; ``server.drop_after`` makes it close the connection after an
    answer without saying so (as a server does with an idle kept-alive connection)."""

    protocol_version = "HTTP/1.1"

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        length = int(self.headers["Content-Length"])
        self.rfile.read(length)
        self.server.seen.append((self.path, self.headers.get("Authorization"), self.client_address))  # type: ignore[attr-defined]
        body = self.path.encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/plain")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)
        self.wfile.flush()
        if self.server.drop_after:  # type: ignore[attr-defined]
            self.close_connection = True

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture(name="recorder")
def recorder_fixture() -> Iterator[ThreadingHTTPServer]:
    server = ThreadingHTTPServer(("127.0.0.1", 0), Recorder)
    server.seen = []  # type: ignore[attr-defined]
    server.drop_after = False  # type: ignore[attr-defined]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def _url(server: ThreadingHTTPServer, prefix: str = "") -> str:
    return f"http://127.0.0.1:{server.server_address[1]}{prefix}"


def test_one_connection_is_kept_and_the_prefix_and_key_are_sent(recorder: ThreadingHTTPServer) -> None:
    lean = KeepAlive(_url(recorder, "/robots"), {"Authorization": "Bearer k"}, timeout=5)
    replies = [lean.post("/v1/policies/arm/act", b"x", "application/msgpack") for _ in range(3)]
    assert [r.body for r in replies] == [b"/robots/v1/policies/arm/act"] * 3
    assert {seen[1] for seen in recorder.seen} == {"Bearer k"}  # type: ignore[attr-defined]
    assert len({seen[2] for seen in recorder.seen}) == 1  # type: ignore[attr-defined]  (one client port)
    lean.close()


def test_a_connection_the_server_closed_is_replaced(recorder: ThreadingHTTPServer) -> None:
    recorder.drop_after = True  # type: ignore[attr-defined]
    lean = KeepAlive(_url(recorder), {}, timeout=5)
    for _ in range(3):
        assert lean.post("/act", b"x", "application/json").status == 200
    assert len({seen[2] for seen in recorder.seen}) == 3  # type: ignore[attr-defined]  (a new one each time)
    lean.close()


def test_each_thread_has_its_own_connection(recorder: ThreadingHTTPServer) -> None:
    lean = KeepAlive(_url(recorder), {}, timeout=5)
    barrier = threading.Barrier(4)

    def robot() -> None:
        barrier.wait()
        for _ in range(5):
            assert lean.post("/act", b"x", "application/json").status == 200

    threads = [threading.Thread(target=robot) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert len(recorder.seen) == 20  # type: ignore[attr-defined]
    assert len({seen[2] for seen in recorder.seen}) == 4  # type: ignore[attr-defined]
    lean.close()


def test_no_server_and_a_silent_server_are_told_apart() -> None:
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        port = closed.getsockname()[1]
    with pytest.raises(KeepAliveUnavailable):
        KeepAlive(f"http://127.0.0.1:{port}", {}, timeout=5).post("/act", b"x", "application/json")
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        lean = KeepAlive(f"http://127.0.0.1:{silent.getsockname()[1]}", {}, timeout=0.3)
        with pytest.raises(KeepAliveTimeout):
            lean.post("/act", b"x", "application/json")
    with pytest.raises(ValueError, match="http"):
        KeepAlive("ftp://robot-server", {}, timeout=1)


def test_the_client_reports_an_unreachable_server_as_a_connection_error() -> None:
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        port = closed.getsockname()[1]
    with pytest.raises(ClientError) as error:
        ClareClient(f"http://127.0.0.1:{port}", "k").act("arm", STATE, "push")
    assert (error.value.status, error.value.code) == (None, "connection_error")


def _canned(*answers: bytes) -> tuple[socket.socket, list[bytes]]:
    """A server that answers the requests of one connection, in turn, with ``answers`` (written as
    they are), then closes it; returns its listening socket and the requests it read."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    requests: list[bytes] = []

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            for answer in answers:
                data = b""
                while b"\r\n\r\n" not in data:
                    data += conn.recv(65536)
                head, _, body = data.partition(b"\r\n\r\n")
                length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
                while len(body) < length:
                    body += conn.recv(65536)
                requests.append(data)
                conn.sendall(answer)

    threading.Thread(target=serve, daemon=True).start()
    return listener, requests


def _lean(listener: socket.socket, **headers: str) -> KeepAlive:
    return KeepAlive(f"http://127.0.0.1:{listener.getsockname()[1]}/api", headers, timeout=5)


def test_answers_framed_by_length_by_chunks_or_by_the_close_are_read_whole() -> None:
    listener, requests = _canned(
        b"HTTP/1.1 100 Continue\r\n\r\n"
        b"HTTP/1.1 200 OK\r\nContent-Type: a/b\r\nContent-Length: 5\r\n\r\nhello",
        b"HTTP/1.1 404 Not Found\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"3;ext=1\r\nabc\r\n0a\r\n0123456789\r\n0\r\nX-Trailer: t\r\n\r\n",
        b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\n\r\nto the end",
    )
    with listener:
        lean = _lean(listener, Authorization="Bearer k")
        first = lean.post("/act", b"{}", "application/json")
        assert (first.status, first.reason, first.content_type, first.body) == (200, "OK", "a/b", b"hello")
        second = lean.post("/act", b"xyz", "application/msgpack")
        assert (second.status, second.reason, second.body) == (404, "Not Found", b"abc0123456789")
        third = lean.post("/act", b"", "application/json")
        assert third.body == b"to the end"
        lean.close()
    assert len(requests) == 3  # one connection carried all three
    head = requests[1].split(b"\r\n\r\n")[0].split(b"\r\n")
    assert head[0] == b"POST /api/act HTTP/1.1"
    assert {b"Authorization: Bearer k", b"Content-Type: application/msgpack", b"Content-Length: 3"} <= set(
        head
    )
    assert requests[1].endswith(b"\r\n\r\nxyz")


def test_a_connection_the_server_will_close_is_not_reused() -> None:
    closing = b"HTTP/1.1 200 OK\r\nConnection: close\r\nContent-Length: 2\r\n\r\nok"
    listener, requests = _canned(closing)
    with listener:
        lean = _lean(listener)
        assert lean.post("/act", b"{}", "application/json").body == b"ok"
        assert getattr(lean._local, "connection", None) is None and lean._all == []
    assert len(requests) == 1


def test_a_broken_or_garbled_answer_is_unavailable_and_bad_headers_are_refused() -> None:
    for answer in (
        b"SSH-2.0-OpenSSH\r\n\r\n",
        b"HTTP/1.1 200 OK\r\nContent-Length: 10\r\n\r\nshort",
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
    ):
        listener, _ = _canned(answer)
        with listener, pytest.raises(KeepAliveUnavailable):
            _lean(listener).post("/act", b"{}", "application/json")
    with pytest.raises(ValueError, match="header"):
        KeepAlive("http://robot-server", {"Authorization": "Bearer k\r\nX-Evil: 1"}, timeout=1)
