"""The dashboard at /dashboard: server-rendered pages a person reads in a browser (no CDN, inline SVG)."""

from service.dashboard.routes import install
from service.dashboard.traffic import ActCall, ActTraffic

__all__ = ["ActCall", "ActTraffic", "install"]
