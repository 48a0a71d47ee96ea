"""The base VLA: frozen encoders, linear projections, a DiT decoder with AdaLN, flow matching.

The names below load on first use (PEP 562), as ``clare.continual``'s do: a module that needs only
the configuration (``clare.policy.configuration``, as the service's request checks do) does not import
torch with it."""

from __future__ import annotations

from typing import TYPE_CHECKING

from clare.lazy import lazy_exports

if TYPE_CHECKING:
    from clare.policy.configuration import PRESETS, PolicyConfig
    from clare.policy.modeling import FlowMatchingPolicy, ObservationEncoding
    from clare.policy.normalize import NormalizationStats

_EXPORTS = {
    "FlowMatchingPolicy": "modeling",
    "NormalizationStats": "normalize",
    "ObservationEncoding": "modeling",
    "PRESETS": "configuration",
    "PolicyConfig": "configuration",
}

__all__ = ["PRESETS", "FlowMatchingPolicy", "NormalizationStats", "ObservationEncoding", "PolicyConfig"]


__getattr__ = lazy_exports(__name__, _EXPORTS)
