"""The dashboard at /dashboard: server-rendered pages a person reads in a browser (no CDN, inline SVG)."""

from service.dashboard.routes import install

__all__ = ["install"]
