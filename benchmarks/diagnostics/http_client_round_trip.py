# ruff: noqa: E402, B023, E501
"""Decompose HTTP round-trip cost: httpx vs http.client against a bare Starlette app and uvicorn."""

import http.client
import subprocess
import sys
import time

import httpx

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from policy_inference import median_seconds

SERVER = r"""
import sys, uvicorn
from starlette.applications import Starlette
from starlette.responses import Response
from starlette.routing import Route
async def echo(request):
    body = await request.body()
    return Response(body, media_type="application/msgpack")
app = Starlette(routes=[Route("/echo", echo, methods=["POST"])])
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning", access_log=False, http=sys.argv[2])
"""


def bench(fn, n=2000):
    return median_seconds(fn, n, warmup=100) * 1e6


body = b"x" * 400
for httpimpl in ("httptools", "h11"):
    port = 18000 + (httpimpl == "h11")
    p = subprocess.Popen([sys.executable, "-c", SERVER, str(port), httpimpl])
    time.sleep(3)
    c = httpx.Client(headers={"Authorization": "Bearer k"})
    url = f"http://127.0.0.1:{port}/echo"
    hx = bench(lambda: c.post(url, content=body, headers={"Content-Type": "application/msgpack"}).content)
    conn = http.client.HTTPConnection("127.0.0.1", port)

    def raw():
        conn.request(
            "POST",
            "/echo",
            body=body,
            headers={"Content-Type": "application/msgpack", "Authorization": "Bearer k"},
        )
        r = conn.getresponse()
        r.read()

    hc = bench(raw)
    import urllib3

    pool = urllib3.HTTPConnectionPool("127.0.0.1", port, maxsize=1)
    u3 = bench(
        lambda: (
            pool.urlopen(
                "POST",
                "/echo",
                body=body,
                headers={"Content-Type": "application/msgpack", "Authorization": "Bearer k"},
            ).data
        )
    )
    print(f"{httpimpl}: httpx {hx:.0f} us, http.client {hc:.0f} us, urllib3 {u3:.0f} us", flush=True)
    p.terminate()
    p.wait()
