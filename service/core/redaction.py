"""No secret in any log line: API keys, tokens and passwords are masked in every record the service's
loggers emit, whatever wrote them.

uvicorn writes each request's path with its query string into the access log (and a WebSocket's into
its error log), so ``/dashboard?key=clare_…`` would put a key into the server log in plain text. The
filter here rewrites a record's message and arguments before any handler formats them: the values of
secret-looking query parameters (``key``, ``token``, ``api_key``, ``access_token``, ...), bearer
credentials of an ``Authorization`` header, and anything shaped like a CLARE key become
``[redacted]``."""

from __future__ import annotations

import logging
import re
from typing import Any

REDACTED = "[redacted]"

# Query parameters whose values are credentials; matched case-insensitively, with - or _ alike.
SECRET_PARAMETERS = (
    "key",
    "api_key",
    "apikey",
    "token",
    "access_token",
    "refresh_token",
    "id_token",
    "auth",
    "authorization",
    "password",
    "passwd",
    "secret",
    "client_secret",
    "session",
    "signature",
    "sig",
)
_NAMES = "|".join(re.escape(name).replace("_", "[-_]") for name in SECRET_PARAMETERS)
_QUERY = re.compile(rf"(?i)([?&;](?:{_NAMES})=)[^&;#\s\"'<>]*")
_BEARER = re.compile(r"(?i)\b(authorization\s*[:=]\s*)?(bearer|basic)\s+[A-Za-z0-9._~+/=-]{16,}")
KEY_PREFIX = "clare_"  # service.registry.keys.KEY_PREFIX: a key is it and 43 URL-safe characters
_KEY = re.compile(rf"{KEY_PREFIX}[A-Za-z0-9_-]{{32,}}")

# The loggers whose records can carry a request's path, header or key.
LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error", "clare", "httpx", "celery")


def redact(text: str) -> str:
    """``text`` with every secret it holds replaced by ``[redacted]``."""
    text = _QUERY.sub(rf"\1{REDACTED}", text)
    text = _BEARER.sub(lambda m: f"{m.group(1) or ''}{m.group(2)} {REDACTED}", text)
    return _KEY.sub(REDACTED, text)


def _clean(value: Any) -> Any:
    return redact(value) if isinstance(value, str) else value


class SecretFilter(logging.Filter):
    """Masks secrets in a record's message and arguments (it never drops a record)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_clean(arg) for arg in record.args)
        elif isinstance(record.args, dict):
            record.args = {name: _clean(value) for name, value in record.args.items()}
        return True


def install(loggers: tuple[str, ...] = LOGGERS) -> None:
    """Put one SecretFilter on each of ``loggers`` (once). A filter on the logger, not on a handler,
    survives uvicorn replacing its handlers when it configures logging after the app is built."""
    for name in loggers:
        logger = logging.getLogger(name)
        if not any(isinstance(f, SecretFilter) for f in logger.filters):
            logger.addFilter(SecretFilter())
