"""``clare serve``: the HTTP API under uvicorn."""

from __future__ import annotations

import typer

from service.core.config import get_settings


def serve(
    host: str = typer.Option("127.0.0.1", help="Interface to listen on."),
    port: int = typer.Option(8000, help="TCP port."),
    dev_no_auth: bool = typer.Option(
        False, "--dev-no-auth", help="Development only: accept every request as admin, without keys."
    ),
) -> None:
    """Run the API (the embedded worker beside it comes with the worker)."""
    import uvicorn

    from service.app import create_app

    settings = get_settings()
    if dev_no_auth:
        settings = settings.model_copy(update={"dev_no_auth": True})
    app = create_app(settings)
    uvicorn.run(app, host=host, port=port, log_level=settings.log_level.lower())
