"""A page of a list: where it starts and how many rows it takes. Every list function of the registry
takes one and answers with up to ``limit + 1`` rows, the last saying that more follow (the API's
pages, ``service.api.pagination``, cut it off and hand out the next cursor)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select


@dataclass(frozen=True)
class Window:
    offset: int = 0
    limit: int | None = None  # None: every row

    def apply(self, statement: Select[Any]) -> Select[Any]:
        """``statement`` (already ordered) cut to this window, plus one row that says whether more follow."""
        statement = statement.offset(self.offset)
        return statement if self.limit is None else statement.limit(self.limit + 1)


EVERYTHING = Window()
