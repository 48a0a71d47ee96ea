"""Process-wide logging: one format for the API, the worker and the CLI."""

from __future__ import annotations

import logging

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str = "INFO") -> None:
    """Set the level of every ``clare`` logger; install a handler once, leaving others' handlers alone."""
    logger = logging.getLogger("clare")
    logger.setLevel(level)
    if not any(getattr(h, "_clare", False) for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(FORMAT))
        handler._clare = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
