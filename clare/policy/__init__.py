"""The base VLA: frozen encoders, linear projections, a DiT decoder with AdaLN, flow matching."""

from clare.policy.configuration import PRESETS, PolicyConfig
from clare.policy.modeling import FlowMatchingPolicy, ObservationEncoding
from clare.policy.normalize import NormalizationStats

__all__ = ["PRESETS", "FlowMatchingPolicy", "NormalizationStats", "ObservationEncoding", "PolicyConfig"]
