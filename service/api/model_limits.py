"""What a policy configuration that arrives over HTTP may ask of this server.

A configuration the model accepts can still be hostile: a ``vision_backbone_path`` makes the server
read a directory of its own file system, and sizes far past any real policy allocate until the
process dies. Both are refused as a 422 ``invalid_policy_config`` before anything is built, for a new
policy's overrides and for every configuration inside an uploaded checkpoint or export.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from clare.policy.configuration import CONFIG_NAME
from service.core.errors import ApiError

# Generous bounds: the paper preset is dim 512, 6 layers, 16 heads, 4 CNN stages of <= 256 channels.
SIZE_LIMITS: dict[str, int] = {
    "dim": 4096,
    "num_layers": 48,
    "num_encoder_layers": 48,
    "num_heads": 128,
    "chunk_size": 1024,
    "n_action_steps": 1024,
    "num_inference_steps": 1000,
    "text_dim": 4096,
}
MAX_CNN_STAGES = 8
MAX_CNN_CHANNELS = 2048
MAX_MLP_RATIO = 16.0
MAX_CAMERA_SIDE = 2048
MAX_CAMERAS = 16
# About 400 MB of float32 weights in the transformer blocks; the paper preset needs about 20 M.
MAX_BLOCK_PARAMETERS = 100_000_000


def _refuse(message: str) -> ApiError:
    return ApiError(422, "invalid_policy_config", message)


def check_served_config(config: dict[str, Any]) -> None:
    """Refuse a PolicyConfig (as ``to_dict`` writes it) that names a server path or is absurdly large."""
    if config.get("vision_backbone_path") or config.get("vision_encoder") == "pretrained":
        raise _refuse(
            "vision_encoder 'pretrained' / vision_backbone_path name a directory on the server, which a "
            "request may not choose; pre-train with `clare pretrain --vision-backbone` and import the result"
        )
    for name, limit in SIZE_LIMITS.items():
        value = config.get(name)
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value > limit):
            raise _refuse(f"{name} must be an integer of at most {limit}, got {str(value)[:40]}")
    channels = config.get("cnn_channels")
    if channels is not None and (
        not isinstance(channels, list | tuple)
        or not 0 < len(channels) <= MAX_CNN_STAGES
        or not all(
            isinstance(c, int) and not isinstance(c, bool) and 0 < c <= MAX_CNN_CHANNELS for c in channels
        )
    ):
        raise _refuse(
            f"cnn_channels must list 1 to {MAX_CNN_STAGES} channel counts of 1..{MAX_CNN_CHANNELS}, "
            f"got {str(channels)[:80]}"
        )
    ratio = config.get("mlp_ratio")
    if ratio is not None and (
        not isinstance(ratio, int | float) or not math.isfinite(ratio) or not 0 < ratio <= MAX_MLP_RATIO
    ):
        raise _refuse(f"mlp_ratio must be a number in (0, {MAX_MLP_RATIO}], got {str(ratio)[:40]}")
    dropout = config.get("dropout")
    if dropout is not None and (
        not isinstance(dropout, int | float) or not math.isfinite(dropout) or not 0 <= dropout < 1
    ):
        raise _refuse(f"dropout must be a number in [0, 1), got {str(dropout)[:40]}")
    blocks = block_parameters(config)
    if blocks > MAX_BLOCK_PARAMETERS:
        raise _refuse(
            f"dim, num_layers, num_encoder_layers and mlp_ratio ask for about {blocks:.3g} parameters in the "
            f"transformer blocks; the limit is {MAX_BLOCK_PARAMETERS:.3g}"
        )
    schema = config.get("schema")
    cameras = schema.get("cameras", {}) if isinstance(schema, dict) else {}
    check_cameras(cameras if isinstance(cameras, dict) else {})


def block_parameters(config: dict[str, Any]) -> float:
    """An estimate of the transformer blocks' weights: per layer attention (4 d^2), the MLP
    (2 r d^2) and the AdaLN modulation (6 d^2). Bounds memory before anything is allocated."""
    dim = config.get("dim", 0) or 0
    layers = (config.get("num_layers", 0) or 0) + (config.get("num_encoder_layers", 0) or 0)
    ratio = config.get("mlp_ratio", 4.0) or 0.0
    return float(layers) * (10 + 2 * float(ratio)) * float(dim) ** 2


def check_cameras(cameras: dict[str, Any]) -> None:
    """At most MAX_CAMERAS cameras, each (height, width) with sides in 1..MAX_CAMERA_SIDE."""
    if len(cameras) > MAX_CAMERAS:
        raise _refuse(f"at most {MAX_CAMERAS} cameras, got {len(cameras)}")
    for name, size in cameras.items():
        if (
            not isinstance(size, list | tuple)
            or len(size) != 2
            or not all(
                isinstance(s, int) and not isinstance(s, bool) and 0 < s <= MAX_CAMERA_SIDE for s in size
            )
        ):
            raise _refuse(
                f"camera {str(name)[:40]!r} must be (height, width) with sides 1..{MAX_CAMERA_SIDE}, "
                f"got {str(size)[:40]}"
            )


def check_uploaded_configs(root: Path) -> None:
    """Every policy configuration (``config.json``) inside an extracted upload passes
    :func:`check_served_config`; one that is not JSON is left to the loader, which refuses it."""
    for path in sorted(root.rglob(CONFIG_NAME)):
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, RecursionError):
            raise _refuse(f"{path.relative_to(root).as_posix()} is not a JSON object") from None
        config = manifest.get("config") if isinstance(manifest, dict) else None
        if isinstance(config, dict):
            check_served_config(config)
