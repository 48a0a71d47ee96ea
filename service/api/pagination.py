"""Pages of every list route: at most ``limit`` items (default 100, at most 1000) from an opaque
``cursor``; when more follow, the answer carries ``X-Next-Cursor`` and a ``Link: <...>; rel="next"``.
The body stays the JSON list it always was, so a client that reads one page reads what it did before.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from typing import TypeVar

from fastapi import Query, Request, Response

from clare_client.protocol import NEXT_CURSOR
from service.core.errors import ApiError
from service.registry.paging import Window

DEFAULT_LIMIT = 100
MAX_LIMIT = 1000
T = TypeVar("T")


def _encode(offset: int) -> str:
    return base64.urlsafe_b64encode(f"o{offset}".encode()).decode().rstrip("=")


def _decode(cursor: str) -> int:
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        offset = int(text[1:]) if text.startswith("o") and text[1:].isdigit() else -1
    except (binascii.Error, UnicodeDecodeError, ValueError):
        offset = -1
    if not 0 <= offset <= 2**31:
        raise ApiError(422, "validation_error", "cursor: not a cursor this API handed out")
    return offset


@dataclass(frozen=True)
class Page:
    """Where a list request starts and how much it takes."""

    request: Request
    limit: int
    offset: int

    @property
    def window(self) -> Window:
        """What the registry reads: this page's rows, and one that says whether more follow."""
        return Window(self.offset, self.limit)

    def finish(self, rows: list[T], response: Response) -> list[T]:
        """This page's rows; sets the next page's cursor on ``response`` when there is one."""
        if len(rows) <= self.limit:
            return rows
        cursor = _encode(self.offset + self.limit)
        url = self.request.url.include_query_params(cursor=cursor, limit=self.limit)
        response.headers[NEXT_CURSOR] = cursor
        response.headers["Link"] = f'<{url}>; rel="next"'
        return rows[: self.limit]


def page(
    request: Request,
    limit: int = Query(DEFAULT_LIMIT, ge=1, le=MAX_LIMIT, description="Items per page."),
    cursor: str | None = Query(
        None, max_length=64, description=f"Where to continue: the previous page's {NEXT_CURSOR} header."
    ),
) -> Page:
    """The dependency of every list route."""
    return Page(request, limit, 0 if cursor is None else _decode(cursor))
