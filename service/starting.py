"""The ASGI app ``clare serve`` listens with while the real one is still being built.

Importing the API (torch, the web stack, the registry) and building it (migrations, the store) takes
many seconds on a cold machine; an orchestrator that probes /healthz meanwhile would restart the
process. So the server listens at once with this shell, which answers /healthz, says 503 starting
to everything else (/readyz included), builds the real app in a thread and, once built, runs its
lifespan (which warms the models) and hands every request to it. A build that fails is logged and
stops the process.

Deliberately free of heavy imports: only the standard library."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import time
from collections.abc import Awaitable, Callable, MutableMapping
from contextlib import AsyncExitStack
from typing import Any

log = logging.getLogger("clare.service")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
Asgi = Callable[[Scope, Receive, Send], Awaitable[None]]

RETRY_AFTER_S = 2
CLOSE_TRY_AGAIN_LATER = 1013


class StartingApp:
    """Listens before ``build`` (which returns the real app, a FastAPI one) has run; then is it."""

    def __init__(self, build: Callable[[], Any]) -> None:
        self.build = build
        self._app: Any = None
        self._stack = AsyncExitStack()
        self._task: asyncio.Task[None] | None = None
        self._started = time.monotonic()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "lifespan":
            await self._lifespan(receive, send)
        elif self._app is not None:
            await self._app(scope, receive, send)
        elif scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": CLOSE_TRY_AGAIN_LATER})
        elif scope.get("path") == "/healthz":
            await _json(send, 200, {"status": "ok"})
        else:
            message = f"starting: the API is being loaded ({time.monotonic() - self._started:.0f} s so far)"
            await _json(send, 503, {"error": {"code": "not_ready", "message": message}}, retry=True)

    async def _lifespan(self, receive: Receive, send: Send) -> None:
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                self._task = asyncio.create_task(self._start())
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                if self._task is not None and not self._task.done():
                    self._task.cancel()  # the build thread finishes on its own; nothing serves it
                await self._stack.aclose()  # the real app's lifespan: its refresher stops
                await send({"type": "lifespan.shutdown.complete"})
                return

    async def _start(self) -> None:
        try:
            app = await asyncio.to_thread(self.build)
            await self._stack.enter_async_context(app.router.lifespan_context(app))
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("the API failed to start; stopping")
            signal.raise_signal(signal.SIGTERM)
            return
        self._app = app
        log.info("the API is loaded (%.1f s after the server listened)", time.monotonic() - self._started)


async def _json(send: Send, status: int, body: dict[str, Any], retry: bool = False) -> None:
    payload = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
    if retry:
        headers.append((b"retry-after", str(RETRY_AFTER_S).encode()))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": payload})
