# ruff: noqa: E402, B023, E501
"""Where the in-server time of an act call goes: model alone, acting.act, the whole ASGI app."""

import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
import numpy as np
import torch

torch.set_num_threads(1)
import act_latency as al
from fastapi.testclient import TestClient

from service import acting
from service.app import create_app
from service.core.config import Settings
from service.core.security import Role, create_api_key
from service.observations import MSGPACK
from service.registry import migrate
from service.registry.session import session_scope

preset = sys.argv[1] if len(sys.argv) > 1 else "tiny"


def med(fn, n=300):
    for _ in range(20):
        fn()
    xs = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        xs.append(time.perf_counter() - t)
    return statistics.median(xs) * 1e3


with tempfile.TemporaryDirectory() as scratch:
    settings = Settings(data_dir=Path(scratch) / "clare")
    settings.ensure_dirs()
    migrate.upgrade(settings.database_url)
    with session_scope(settings.database_url) as s:
        admin = create_api_key(s, Role.admin, "a")[1]
        robot = create_api_key(s, Role.robot, "r")[1]
    app = create_app(settings)
    from starlette.concurrency import run_in_threadpool as rit

    from service.api.deps import authenticate, bearer_key
    from service.api.routes.act import _record, _response
    from service.observations import media_type

    async def lean(request):
        start = time.perf_counter()
        svc = request.app.state.services
        await authenticate(svc, bearer_key(request.headers.get("authorization")), Role.robot)
        kind = media_type(request.headers.get("content-type"))
        body = await request.body()
        result = await rit(acting.act, svc.pool, request.path_params["policy"], body, kind, start)
        _record(svc, result)
        return _response(result)

    if "--lean" in sys.argv:
        app.router.routes.insert(
            0,
            __import__("starlette.routing").routing.Route(
                "/v1/policies/{policy}/act", lean, methods=["POST"]
            ),
        )
    with TestClient(app) as tc:
        r = tc.post(
            "/v1/policies",
            headers={"Authorization": f"Bearer {admin}"},
            json={
                "name": "p",
                "feature_schema": al.SCHEMAS["state"].to_dict(),
                "preset": preset,
                "overrides": {"text_encoder": "hashed"},
            },
        )
        r.raise_for_status()
        body, _ = al.encode(al.observation(al.SCHEMAS["state"], np.random.default_rng(0)), "msgpack")
        svc = app.state.services
        res = acting.act(svc.pool, "p", body, MSGPACK, time.perf_counter())
        loaded = svc.pool.model_for(svc.pool.info("p"), None)
        from service.observations import decode

        info = svc.pool.info("p")
        batch = decode(body, MSGPACK, info.schema).batch(info.schema)
        with torch.inference_mode():
            m = med(lambda: loaded.model.predict_with_routing(batch, seed=0))
        m2 = med(lambda: loaded.model.predict_with_routing(batch, seed=0))
        a = med(lambda: acting.act(svc.pool, "p", body, MSGPACK, time.perf_counter()))
        d = med(lambda: decode(body, MSGPACK, info.schema).batch(info.schema))
        from service.api.routes.act import _record, _response

        e = med(lambda: _response(res))
        rec = med(lambda: _record(svc, res))
        # the ASGI app called directly, no network
        headers = [
            (b"host", b"testserver"),
            (b"content-type", MSGPACK.encode()),
            (b"authorization", f"Bearer {robot}".encode()),
            (b"content-length", str(len(body)).encode()),
        ]

        async def call():
            scope = {
                "type": "http",
                "asgi": {"version": "3.0"},
                "http_version": "1.1",
                "method": "POST",
                "scheme": "http",
                "path": "/v1/policies/p/act",
                "raw_path": b"/v1/policies/p/act",
                "query_string": b"",
                "root_path": "",
                "headers": headers,
                "client": ("127.0.0.1", 1),
                "server": ("127.0.0.1", 80),
            }
            sent = False

            async def receive():
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                await asyncio.sleep(3600)

            out = []

            async def send(msg):
                out.append(msg)

            await app(scope, receive, send)
            assert out[0]["status"] == 200, out

        real = loaded.model.predict_with_routing
        with torch.inference_mode():
            cached = real(batch, seed=0)
        if "--fake" in sys.argv:
            loaded.model.predict_with_routing = lambda *a, **k: cached
            a = med(lambda: acting.act(svc.pool, "p", body, MSGPACK, time.perf_counter()))
        loop = asyncio.new_event_loop()

        async def many(n):
            for _ in range(30):
                await call()
            xs = []
            for _ in range(n):
                t = time.perf_counter()
                await call()
                xs.append(time.perf_counter() - t)
            return statistics.median(xs) * 1e3

        asg = loop.run_until_complete(many(1000))
        from starlette.concurrency import run_in_threadpool

        async def hops(n):
            xs = []
            for _ in range(n):
                t = time.perf_counter()
                await run_in_threadpool(lambda: None)
                xs.append(time.perf_counter() - t)
            return statistics.median(xs) * 1e3

        hop = loop.run_until_complete(hops(1000))

        async def exhops(n):
            xs = []
            for _ in range(n):
                t = time.perf_counter()
                await asyncio.get_running_loop().run_in_executor(None, lambda: None)
                xs.append(time.perf_counter() - t)
            return statistics.median(xs) * 1e3

        exhop = loop.run_until_complete(exhops(1000))
        print(f"hop anyio {hop:.3f} ms, executor {exhop:.3f} ms")
        if "--profile" in sys.argv:
            import cProfile
            import pstats

            pr = cProfile.Profile()
            pr.enable()
            for _ in range(2000):
                loop.run_until_complete(call())
            pr.disable()
            pstats.Stats(pr).sort_stats("cumulative").print_stats(45)
        print(
            f"{preset}: model (inference_mode) {m:.2f} ms, model (grad mode) {m2:.2f}, acting.act {a:.2f}, decode {d:.3f}, encode {e:.3f}, record {rec:.3f}, ASGI app {asg:.2f}"
        )
