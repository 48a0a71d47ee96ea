# ruff: noqa: E402, E501
"""Where one act POST's time goes, step by step: a per-request timeline of client and server.

The server is the app under uvicorn with its steps timestamped (time.perf_counter, the monotonic clock
that client and server processes share on Linux): the outermost middleware's entry, the route's first
line, the hop to the worker thread, the model call, the hop back, the encoding, the send. The client is
ClareClient's kept-alive connection; it sleeps between requests, as a robot does between control
steps, so every request meets caches the rest of the machine left cold. Medians per step are printed.

Run: ``.venv/bin/python benchmarks/diagnostics/act_timeline.py [tiny|small] [REQUESTS] [--root DIR]``;
``--root`` serves the code of another checkout (a worktree of an earlier commit) to compare with.
"""

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def serve(port: int) -> None:
    """The instrumented server (run as a child process, from the checkout it measures)."""
    import json

    import torch
    import uvicorn

    import service.serving.act as acting
    import service.serving.batching as batching
    import service.serving.routes as route
    from service.app import create_app
    from service.core.config import get_settings

    torch.set_num_threads(1)
    log: list[dict[str, float]] = []
    now: dict[str, float] = {}

    def timed(module: object, name: str, before: str, after: str) -> None:
        inner = getattr(module, name)

        def wrapper(*args: object, **kwargs: object) -> object:
            now[before] = time.perf_counter()
            result = inner(*args, **kwargs)
            now[after] = time.perf_counter()
            return result

        setattr(module, name, wrapper)

    timed(acting, "act", "thread_in", "thread_out")
    timed(batching, "predict_batch", "model_in", "model_out")
    timed(route, "_response", "encode_in", "encode_out")
    hop = route.run_in_threadpool

    async def timed_hop(fn, *args):  # type: ignore[no-untyped-def]
        now["route_hop"], now["route_start"] = time.perf_counter(), args[-1]
        return await hop(fn, *args)

    route.run_in_threadpool = timed_hop
    app = create_app(get_settings())

    async def outer(scope, receive, send):  # type: ignore[no-untyped-def]
        if scope.get("path") == "/timeline":
            body = json.dumps(log).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 200,
                    "headers": [(b"content-length", str(len(body)).encode())],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        if scope["type"] != "http" or not scope["path"].endswith("/act"):
            await app(scope, receive, send)
            return
        now.clear()
        now["enter"] = time.perf_counter()

        async def timed_send(message):  # type: ignore[no-untyped-def]
            if message["type"] == "http.response.start":
                now["send_start"] = time.perf_counter()
            await send(message)
            if message["type"] == "http.response.body":
                now["sent"] = time.perf_counter()

        await app(scope, receive, timed_send)
        log.append(dict(now))

    uvicorn.run(outer, host="127.0.0.1", port=port, log_level="warning", access_log=False)


STEPS = (
    ("client -> server's outermost middleware", "c0", "enter"),
    ("middlewares and routing -> act route", "enter", "route_start"),
    ("route -> thread hop", "route_start", "route_hop"),
    ("thread hop", "route_hop", "thread_in"),
    ("decode, lookup, batcher -> model", "thread_in", "model_in"),
    ("model -> acting.act returns", "model_out", "thread_out"),
    ("hop back to the event loop", "thread_out", "encode_in"),
    ("encode the answer", "encode_in", "encode_out"),
    ("-> response start", "encode_out", "send_start"),
    ("send", "send_start", "sent"),
    ("sent -> client has the answer", "sent", "c1"),
    ("client decodes msgpack", "c1", "c2"),
)


def measure(preset: str, requests: int, root: Path) -> None:
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
    import act_latency as al
    import httpx
    import numpy as np

    from clare_client import msgpack_numpy
    from clare_client.keepalive import KeepAlive

    schema = al.SCHEMAS["state"]
    with tempfile.TemporaryDirectory() as scratch:
        data_dir = Path(scratch) / "clare"
        admin, robot = al.registry_with_keys(data_dir)
        port = al.free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
        env.update(CLARE_DATA_DIR=str(data_dir), CLARE_LOG_LEVEL="WARNING", PYTHONPATH=str(root))
        server = subprocess.Popen([sys.executable, __file__, "--serve", str(port)], env=env, cwd=root)
        base = f"http://127.0.0.1:{port}"
        try:
            for _ in range(600):
                try:
                    httpx.get(base + "/healthz", timeout=1)
                    break
                except httpx.TransportError:
                    time.sleep(0.2)
            body, _ = al.encode(al.observation(schema, np.random.default_rng(0)), "msgpack")
            httpx.post(
                f"{base}/v1/policies",
                headers={"Authorization": f"Bearer {admin}"},
                json={
                    "name": "p",
                    "feature_schema": schema.to_dict(),
                    "preset": preset,
                    "overrides": {"text_encoder": "hashed"},
                },
                timeout=300,
            ).raise_for_status()
            client = KeepAlive(base, {"Authorization": f"Bearer {robot}"}, timeout=60)
            for _ in range(10):
                client.post("/v1/policies/p/act", body, al.MSGPACK)
            httpx.get(base + "/timeline")
            marks = []
            for _ in range(requests):
                c0 = time.perf_counter()
                reply = client.post("/v1/policies/p/act", body, al.MSGPACK)
                c1 = time.perf_counter()
                msgpack_numpy.unpackb(reply.body)
                marks.append({"c0": c0, "c1": c1, "c2": time.perf_counter()})
                time.sleep(0.02)
            server_marks = httpx.get(base + "/timeline").json()[-requests:]
        finally:
            server.terminate()
            server.wait()
    rows = [{**c, **s} for c, s in zip(marks, server_marks, strict=True)]
    for label, start, end in STEPS:
        print(f"{label:42s} {np.median([r[end] - r[start] for r in rows]) * 1e3:6.3f} ms")
    outside = [(r["c2"] - r["c0"]) - (r["model_out"] - r["model_in"]) for r in rows]
    print(
        f"{'all but the model call':42s} {np.median(outside) * 1e3:6.3f} ms  ({preset}, {requests} requests, {root})"
    )


if __name__ == "__main__":
    if sys.argv[1:2] == ["--serve"]:
        serve(int(sys.argv[2]))
    else:
        args = [a for a in sys.argv[1:] if not a.startswith("--root")]
        root = Path(sys.argv[sys.argv.index("--root") + 1]) if "--root" in sys.argv else ROOT
        args = [a for a in args if a != str(root)]
        measure(args[0] if args else "tiny", int(args[1]) if len(args) > 1 else 150, root)
