"""Process-wide logging: one format for the API, the worker and the CLI, and no secret in any line
(service.core.redaction)."""

from __future__ import annotations

import logging

from service.core import redaction

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str = "INFO") -> None:
    """Set the level of every ``clare`` logger; install a handler once, leaving others' handlers alone;
    mask secrets in the records of the loggers that can carry them (uvicorn's access log included)."""
    redaction.install()
    logger = logging.getLogger("clare")
    logger.setLevel(level)
    if not any(getattr(h, "_clare", False) for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(FORMAT))
        handler._clare = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
