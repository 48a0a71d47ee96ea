"""Registry tables. Every change here needs an Alembic revision in ``migrations/versions``."""

from __future__ import annotations

from typing import Any

from sqlalchemy import JSON, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.registry.base import Base, TimestampMixin


class Policy(TimestampMixin, Base):
    """One continually learning robot policy: a base checkpoint, its feature schema, its stages."""

    __tablename__ = "policies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True, nullable=False)
    description: Mapped[str] = mapped_column(Text, default="", nullable=False)
    feature_schema: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
